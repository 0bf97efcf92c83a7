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


def warmup() -> None:
    """Compile (or load from Numba's on-disk cache) every kernel the labels use, on a toy frame.

    A cold compile takes 15-30 s; call this once in a driver before starting worker processes,
    so that the workers load the cache instead of compiling side by side. The kernels are
    serial (no Numba threading), so calling them before a fork is safe.
    """
    import numpy as np

    from ..config import PrepConfig
    from ..readers.calib import Calibration
    from .frame import compute_frame
    from .pairs import pair_labels

    K = np.array([[100.0, 0.0, 60.0], [0.0, 100.0, 20.0], [0.0, 0.0, 1.0]])
    T_C0_L = np.eye(4)
    T_C0_L[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    calib = Calibration(P2=np.hstack([K, np.zeros((3, 1))]), T_C0_L=T_C0_L)
    rng = np.random.default_rng(0)
    scan = np.concatenate([rng.normal(size=(500, 3)) * 10, np.zeros((500, 1))], 1).astype(np.float32)
    f = compute_frame(scan, np.zeros((40, 120, 3), np.uint8), calib, PrepConfig())
    p = pair_labels(f, f, np.eye(4), np.eye(4), calib, PrepConfig(), with_correspondences=True, seed=0)
    view_similarity(p.visible_columns, f.camera_points, 200, 10)
    from .block import pair_seeds, visible_columns_block

    visible_columns_block(
        [f], np.zeros((1, 2), np.int64), np.zeros((1, 2), np.int64), np.eye(4)[None], np.eye(4), PrepConfig()
    )
    pair_seeds(0, "00", np.zeros(1, np.int64), np.zeros(1, np.int64))
    from .overlap import lidar_overlap_yaw

    lidar_overlap_yaw(f, f, np.eye(4), np.eye(4), calib, PrepConfig())
