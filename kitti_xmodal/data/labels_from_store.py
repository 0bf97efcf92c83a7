"""Plain label functions over arrays read from the store (no torch, no zarr).

Everything a training method needs beyond the stored arrays themselves is derived here, so
that other methods reuse one definition: per-view similarities for any view setting (paper
Eq. 9 in the per-point reading of docs/paper-notes.md §5), positive and far-negative candidates
from the pair table and the poses, and the subsampling and rescaling of pixel
correspondences.
"""

from __future__ import annotations

import numpy as np

from ..labels.views import view_similarity


def num_views(width: int, view_stride: int) -> int:
    """n_v = W // Δ (docs/paper-notes.md §3)."""
    return int(width) // int(view_stride)


def check_view_setting(width: int, view_width: int, view_stride: int) -> None:
    """Reject view settings that cannot tile a W-column panorama."""
    if view_stride <= 0 or view_width <= 0:
        raise ValueError(f"view width and stride must be positive, got L={view_width}, Δ={view_stride}")
    if view_width > width:
        raise ValueError(f"view width L={view_width} exceeds the range image width W={width}")
    if width % view_stride:
        # A stride that does not divide W would make the last view overlap the first by a
        # different amount than the others, and a yaw shift would no longer only reorder views.
        raise ValueError(f"view stride Δ={view_stride} does not divide the range image width W={width}")


def view_similarity_from_columns(
    visible_columns: np.ndarray, camera_points: np.ndarray | int, view_width: int, view_stride: int
) -> np.ndarray:
    """Per-view similarity S of each circular view from per-column visible-point counts: Eq. 9 as
    the store computes it (`kitti_xmodal.labels.view_similarity`), for settings that tile the panorama.

    Args:
        visible_columns: (..., W) counts of visible camera points of t1 per range column of t2.
        camera_points: (...) or scalar, |P'_t1| for each row.
        view_width: L, columns per view; view_stride: Δ, columns between view starts.
    Returns:
        (..., W // Δ) float32; view j covers columns Δ·j … Δ·j + L - 1 modulo W, and
        S_j = (visible points in those columns) / |P'_t1| (0 where |P'_t1| = 0).
    """
    cols = np.asarray(visible_columns)
    if cols.ndim < 1:
        raise ValueError("visible_columns needs a trailing column axis")
    check_view_setting(cols.shape[-1], view_width, view_stride)
    denom = np.asarray(camera_points)
    if np.any(denom < 0):
        raise ValueError("camera_points must be non-negative")
    return view_similarity(cols, np.broadcast_to(denom, cols.shape[:-1]), view_width, view_stride)


def camera_positions(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_W_C2 -> (N, 3) camera centres in the world frame."""
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    return poses[:, :3, 3].astype(np.float64)


def positive_pairs(
    pairs: np.ndarray,
    pair_distance: np.ndarray,
    pair_corr: np.ndarray,
    corr_count: np.ndarray,
    frame_ok: np.ndarray,
    max_distance: float,
    min_correspondences: int = 1,
    include_self: bool = True,
) -> np.ndarray:
    """Row indices into `pairs` usable as (t1, positive t2) training pairs.

    A positive lies within `max_distance` (τd+ = 3 m), has at least `min_correspondences`
    stored pixel correspondences, and both frames are valid. Self pairs (t2 = t1) are the
    image's own scan; `include_self=False` drops them for methods that want a displaced cloud.

    Args: pairs (P, 2) int, pair_distance (P,), pair_corr (P,) index into the correspondence
    rows or -1, corr_count (Q,), frame_ok (N,) bool.
    Returns: (K,) int64 pair rows in increasing order (so grouped by t1 when pairs are sorted).
    """
    pairs = np.asarray(pairs)
    pc = np.asarray(pair_corr).astype(np.int64)
    counts = np.asarray(corr_count).astype(np.int64)
    ok = np.asarray(frame_ok).astype(bool)
    has = pc >= 0
    n_corr = np.zeros(len(pc), np.int64)
    n_corr[has] = counts[pc[has]]
    keep = has & (n_corr >= max(1, int(min_correspondences)))
    keep &= np.asarray(pair_distance) <= max_distance
    keep &= ok[pairs[:, 0]] & ok[pairs[:, 1]]
    if not include_self:
        keep &= pairs[:, 0] != pairs[:, 1]
    return np.flatnonzero(keep).astype(np.int64)


def far_mask(positions: np.ndarray, t1: int, min_distance: float, frame_ok: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: frames whose camera lies more than `min_distance` (τd- = 20 m) from camera t1."""
    d = np.linalg.norm(positions - positions[t1], axis=1)
    mask = d > min_distance
    if frame_ok is not None:
        mask &= np.asarray(frame_ok, bool)
    return mask


def draw_correspondence_anchors(
    image_uv: np.ndarray,
    range_rc: np.ndarray,
    n_s: int,
    rng: np.random.Generator,
    image_scale: tuple[float, float] = (1.0, 1.0),
    range_scale: tuple[float, float] = (1.0, 1.0),
    image_size: tuple[int, int] | None = None,
    range_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rescale the correspondences of one pair to the network grids and draw n_s of them.

    Pixel centres sit at integer coordinates (docs/CONTRACTS.md), so a coordinate x in a grid
    scaled by s maps to (x + 0.5)·s - 0.5; range pixels take the resized pixel that contains
    the old pixel's centre. Downscaling can land several correspondences on one range pixel
    (or one image pixel); only one per pixel is kept, because the pixel loss treats every other
    sampled pixel as a negative of an anchor and a duplicate would be its own negative.

    Args:
        image_uv: (Q, 2) float (u, v) in stored network-image pixels.
        range_rc: (Q, 2) int (row, col) in stored range pixels.
        n_s: number of anchors; fewer available ones are padded and marked invalid.
        image_scale: (sx, sy) new/old image size; range_scale: (s_row, s_col) new/old range size.
        image_size, range_size: (h, w) / (H, W) of the output grids, for clipping.
    Returns:
        uv (n_s, 2) float32, rc (n_s, 2) int64, valid (n_s,) bool.
    """
    if n_s <= 0:
        raise ValueError(f"n_s must be positive, got {n_s}")
    uv = np.asarray(image_uv, np.float64).reshape(-1, 2)
    rc = np.asarray(range_rc, np.int64).reshape(-1, 2)
    if len(uv) != len(rc):
        raise ValueError(f"{len(uv)} image points but {len(rc)} range points")
    if image_scale != (1.0, 1.0):
        uv = (uv + 0.5) * np.asarray(image_scale, np.float64) - 0.5
    if range_scale != (1.0, 1.0):
        rc = np.floor((rc + 0.5) * np.asarray(range_scale, np.float64)).astype(np.int64)
    if image_size is not None:
        uv[:, 0] = np.clip(uv[:, 0], 0, image_size[1] - 1)
        uv[:, 1] = np.clip(uv[:, 1], 0, image_size[0] - 1)
    if range_size is not None:
        rc[:, 0] = np.clip(rc[:, 0], 0, range_size[0] - 1)
        rc[:, 1] = np.clip(rc[:, 1], 0, range_size[1] - 1)

    order = rng.permutation(len(uv))
    uv, rc = uv[order], rc[order]
    if len(uv):
        # After the random permutation, np.unique's first occurrence is a random representative.
        ipix = np.floor(uv + 0.5).astype(np.int64)
        _, first_r = np.unique(rc[:, 0] * (1 << 32) + rc[:, 1], return_index=True)
        keep = np.zeros(len(uv), bool)
        keep[first_r] = True
        key_i = ipix[:, 1] * (1 << 32) + ipix[:, 0]
        _, first_i = np.unique(np.where(keep, key_i, -1 - np.arange(len(uv))), return_index=True)
        keep2 = np.zeros(len(uv), bool)
        keep2[first_i] = True
        sel = np.flatnonzero(keep & keep2)
        sel = np.sort(sel)[:n_s]  # sorted positions in the permuted order: still a random subset
        uv, rc = uv[sel], rc[sel]

    out_uv = np.zeros((n_s, 2), np.float32)
    out_rc = np.zeros((n_s, 2), np.int64)
    valid = np.zeros(n_s, bool)
    k = len(uv)
    out_uv[:k] = uv
    out_rc[:k] = rc
    valid[:k] = True
    return out_uv, out_rc, valid


def roll_yaw(
    range_image: np.ndarray,
    view_sim: np.ndarray,
    corr_rc: np.ndarray,
    corr_valid: np.ndarray,
    k_views: int,
    view_stride: int,
):
    """Rotate a cloud by the yaw of ``k_views`` view strides, with its labels.

    range_image (H, W) shifts circularly by s = k_views · view_stride columns (an exact yaw
    rotation, docs/paper-notes.md §2); view j of the result is view j - k_views of the input, so
    ``view_sim`` (n_v,) rolls by k_views; correspondence columns (corr_rc[..., 1]) move by s
    modulo W where ``corr_valid`` holds (padding is left alone).
    Returns new (range_image, view_sim, corr_rc).
    """
    width = range_image.shape[-1]
    s = int(k_views) * int(view_stride)
    rc = corr_rc.copy()
    rc[corr_valid, 1] = (rc[corr_valid, 1] + s) % width
    return np.roll(range_image, s, axis=-1), np.roll(view_sim, int(k_views), axis=-1), rc


def mirror_pair(
    image: np.ndarray,
    corr_uv: np.ndarray,
    corr_rc: np.ndarray,
    corr_valid: np.ndarray,
    range_image: np.ndarray,
    visible_columns: np.ndarray,
):
    """Mirror an image and its positive cloud left-right together, with their labels.

    The image's columns reverse (u -> w - 1 - u, pixel centres at integers); the range image
    mirrors about its forward column: with col = floor((yaw / pi + 1) W / 2), negating the yaw
    (y -> -y) maps column c to W - 1 - c exactly, and ``visible_columns`` (W,) goes alike, so view
    similarities recomputed from it are those of the mirrored views. Correspondences still pair
    the same content. The result is the same street seen in a mirror (traffic on the other side),
    not a place of the training set: another image of the same geometry, which the camera offset
    from the LiDAR axis and the principal point off the image centre perturb by a few pixels.
    image (h, w, 3); corr_uv (n, 2) float (u, v); corr_rc (n, 2) int (row, col); padding (rows where
    ``corr_valid`` is False) is left alone. Returns new (image, corr_uv, corr_rc, range_image,
    visible_columns).
    """
    w, width = image.shape[1], range_image.shape[-1]
    uv, rc = corr_uv.copy(), corr_rc.copy()
    uv[corr_valid, 0] = (w - 1) - uv[corr_valid, 0]
    rc[corr_valid, 1] = (width - 1) - rc[corr_valid, 1]
    return image[:, ::-1], uv, rc, range_image[..., ::-1], visible_columns[..., ::-1]


def range_column_of_image_column(u: np.ndarray | float, K: np.ndarray, T_L_C: np.ndarray, width: int) -> np.ndarray:
    """Range-image column (continuous, in [0, W)) that the ray of image column u points at.

    The ray goes through the principal row (v = c_y) and is turned into the LiDAR frame by
    ``T_L_C``'s rotation; its column follows the spherical projection's rule,
    col = (yaw / pi + 1) W / 2 with yaw = -atan2(y, x). Only the direction counts: the camera sits
    |t| = 29 cm from the LiDAR axis on KITTI, so a point r metres away can lie up to
    W |t| / (2 pi r) columns off this column (about 8 of 900 at 5 m, 2 at 20 m). A cut along it
    therefore splits near objects a few columns differently in the image and in the cloud;
    `splice_frames` drops the correspondences that fall on different sides.
    """
    u = np.asarray(u, np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], np.zeros_like(u), np.ones_like(u)], -1) @ np.asarray(T_L_C)[:3, :3].T
    return np.mod(0.5 * (-np.arctan2(d[..., 1], d[..., 0]) / np.pi + 1.0) * width, width)


def splice_frames(images, ranges, visible_columns, corr_uv, corr_rc, camera_points, cut_u, cut_col):
    """One training frame made of column strips of k frames, image and cloud cut along the same rays.

    Each frame comes with its *self* pair (image t, cloud t): the cut that splits the image at
    column u splits the cloud at the range column the same ray points at
    (`range_column_of_image_column`), so strip i of the image and sector i of the cloud show one
    place. A model can no longer recognise a training image as a whole; it has to match what it
    sees strip by strip.

    Args:
        images: k arrays (h, w, 3); ranges: k arrays (H, W); visible_columns: k arrays (W,), the
            self pair's visible camera points per range column.
        corr_uv, corr_rc: k arrays (n_i, 2) of the self pair's stored correspondences (u, v) float
            and (row, col) int.
        camera_points: k values, |P'_t| of each frame.
        cut_u: (k-1,) increasing image columns; image strip i holds the pixels with
            cut_u[i-1] <= column < cut_u[i] (cut_u[-1] = 0, cut_u[k-1] = w).
        cut_col: (k-1,) increasing range columns of the same cuts; sector i holds the range
            columns with cut_col[i-1] <= column < cut_col[i], where the first sector starts at
            column 0 (straight behind) and the last one ends at W: the view behind the car is
            split where it is least looked at.
    Returns:
        image (h, w, 3), range (H, W), visible_columns (W,), corr_uv (n, 2), corr_rc (n, 2),
        camera_points (int). A correspondence is kept where its pixel and its range column lie
        in the strip and sector of its own frame. |P'| of the result is estimated per strip as
        the strip's visible count divided by its frame's visible fraction (visible / |P'|),
        which keeps the view similarities on the scale of the unspliced frames.
    """
    k = len(images)
    cut_u = np.asarray(cut_u, np.int64)
    cut_col = np.asarray(cut_col, np.int64)
    if not (len(ranges) == len(visible_columns) == len(corr_uv) == len(corr_rc) == len(camera_points) == k) or k < 1:
        raise ValueError(
            "splice_frames needs the same number (>= 1) of images, ranges, visible columns, correspondences and camera counts"
        )
    if cut_u.shape != (k - 1,) or cut_col.shape != (k - 1,):
        raise ValueError(
            f"{k} frames need {k - 1} cuts in the image and in the cloud, got {cut_u.shape} and {cut_col.shape}"
        )
    h, w = images[0].shape[:2]
    width = ranges[0].shape[-1]
    if np.any(np.diff(cut_u) <= 0) or np.any(cut_u <= 0) or np.any(cut_u >= w):
        raise ValueError(f"image cuts must increase strictly inside (0, {w}), got {cut_u.tolist()}")
    if np.any(np.diff(cut_col) <= 0) or np.any(cut_col <= 0) or np.any(cut_col >= width):
        raise ValueError(f"range cuts must increase strictly inside (0, {width}), got {cut_col.tolist()}")
    strip = np.searchsorted(cut_u, np.arange(w), side="right")  # (w,) frame of each image column
    sector = np.searchsorted(cut_col, np.arange(width), side="right")  # (W,) frame of each range column
    image = np.stack(images)[strip, :, np.arange(w)].transpose(1, 0, 2)
    rng = np.stack(ranges)[sector, :, np.arange(width)].T
    vis_all = np.stack([np.asarray(v) for v in visible_columns])
    vis = vis_all[sector, np.arange(width)]
    cp = 0.0
    uv_out, rc_out = [], []
    for i in range(k):
        mine = sector == i
        total = vis_all[i].sum()
        if total > 0:
            cp += vis_all[i][mine].sum() * float(camera_points[i]) / total
        uv, rc = np.asarray(corr_uv[i]), np.asarray(corr_rc[i])
        px = np.clip(np.floor(uv[:, 0] + 0.5).astype(np.int64), 0, w - 1)
        keep = (strip[px] == i) & (sector[np.clip(rc[:, 1], 0, width - 1)] == i)
        uv_out.append(uv[keep])
        rc_out.append(rc[keep])
    return (
        np.ascontiguousarray(image),
        np.ascontiguousarray(rng),
        vis,
        np.concatenate(uv_out),
        np.concatenate(rc_out),
        int(round(cp)),
    )
