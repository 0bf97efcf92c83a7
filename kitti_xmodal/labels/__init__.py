"""Labels of the store: per frame (`compute_frame`), per pair (`pair_labels`), pair mining and view similarity."""

from importlib import import_module

from .views import view_similarity, view_sums

# The frame and pair labels pull in the Numba kernels (about 2 s to import); the view similarity
# is plain NumPy that the training data uses too, so only what is asked for gets imported.
_LAZY = {
    "FrameData": ".frame",
    "compute_frame": ".frame",
    "PairLabels": ".pairs",
    "mine_pairs": ".pairs",
    "pair_labels": ".pairs",
    "pair_correspondences": ".pairs",
    "visible_columns_block": ".block",
    "pair_seeds": ".block",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "FrameData",
    "PairLabels",
    "compute_frame",
    "mine_pairs",
    "pair_correspondences",
    "pair_labels",
    "pair_seeds",
    "view_similarity",
    "visible_columns_block",
    "view_sums",
    "warmup",
]


def warmup(part: str | None = None) -> None:
    """Compile (or load from Numba's on-disk cache) the kernels the labels use, on a toy frame.

    A cold compile takes 30-40 s in all (`compute_frame` ~8 s, the block visibility ~9 s, the
    correspondences ~15 s on a 2-core AMD EPYC); a warm cache loads in well under a second.
    ``part`` picks one group: ``"visibility"`` (`visible_columns_block`, the seeds) or
    ``"correspondences"`` (`pair_correspondences`), so that two worker processes
    can compile one each, side by side, and then load the other's from the cache; None: all of
    them. The kernels are serial (no Numba threading), so calling them before a fork is safe.
    """
    import numpy as np

    from ..config import PrepConfig
    from ..readers.calib import Calibration
    from .frame import compute_frame

    K = np.array([[100.0, 0.0, 60.0], [0.0, 100.0, 20.0], [0.0, 0.0, 1.0]])
    T_C0_L = np.eye(4)
    T_C0_L[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    calib = Calibration(P2=np.hstack([K, np.zeros((3, 1))]), T_C0_L=T_C0_L)
    rng = np.random.default_rng(0)
    scan = np.concatenate([rng.normal(size=(500, 3)) * 10, np.zeros((500, 1))], 1).astype(np.float32)
    cfg = PrepConfig()
    f = compute_frame(scan, np.zeros((40, 120, 3), np.uint8), calib, cfg)
    if part in (None, "visibility"):
        from .block import pair_seeds, visible_columns_block

        one = np.zeros((1, 2), np.int64)
        vc = visible_columns_block([f], one, one, np.eye(4)[None], np.eye(4), cfg)
        view_similarity(vc, np.array([f.camera_points]), 200, 10)
        pair_seeds(0, "00", np.zeros(1, np.int64), np.zeros(1, np.int64))
    if part in (None, "correspondences"):
        from .pairs import pair_correspondences

        pair_correspondences(f, f, np.eye(4), np.eye(4), calib, cfg, 0)
    if part is None:
        from .overlap import lidar_overlap_yaw
        from .pairs import pair_labels

        pair_labels(f, f, np.eye(4), np.eye(4), calib, cfg, with_correspondences=True, seed=0)

        lidar_overlap_yaw(f, f, np.eye(4), np.eye(4), calib, cfg)
