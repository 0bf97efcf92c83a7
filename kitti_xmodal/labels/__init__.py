"""Labels of the store: per frame (`compute_frame`), per pair (`pair_labels`), pair mining and view similarity."""
from .frame import FrameData, compute_frame
from .pairs import PairLabels, mine_pairs, pair_labels, subsample
from .views import view_similarity, view_sums

__all__ = ["FrameData", "PairLabels", "compute_frame", "mine_pairs", "pair_labels", "subsample",
           "view_similarity", "view_sums"]
