"""The README's Python quickstart runs as written and scores descriptors as the protocol says."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _quickstart() -> str:
    text = (REPO / "README.md").read_text()
    found = re.findall(r"<!-- quickstart -->\s*```python\n(.*?)```", text, re.S)
    assert len(found) == 1, "README.md lost its quickstart"
    return found[0]


def test_quickstart_runs_and_its_recall_follows_the_descriptors(prep_store):
    """Oracle descriptors: image t is one-hot at t; cloud u is one-hot at u and half at u - k (mod N). So
    query t scores its own cloud 1, cloud t + k (mod N) 0.5 and every other 0: with its own cloud removed
    (the protocol), its top-1 is cloud t + k, a success exactly when that frame lies within 10 m,
    which the test computes from the stored poses with plain NumPy. k is chosen so that some
    queries succeed and some fail, which also tells a search that kept the own cloud apart."""
    pytest.importorskip("torch")
    from kitti_xmodal.data import FrameDataset
    from kitti_xmodal.store import open_store

    seq = open_store(prep_store)["00"]
    poses = seq.pose[:]
    n = len(poses)
    c0, c1 = FrameDataset(prep_store, "00", crop_to_camera=True).camera_columns
    image_row = {seq.image[i].tobytes(): i for i in range(n)}
    crop_row = {np.ascontiguousarray(seq.range[i][:, c0:c1]).tobytes(): i for i in range(n)}

    def image_descriptor(image):
        t = image_row[np.round(image.numpy().transpose(1, 2, 0) * 255).astype(np.uint8).tobytes()]
        return np.eye(n)[t]

    def cloud_descriptor(crop):
        t = crop_row[crop.numpy()[0].tobytes()]
        d = np.eye(n)[t]
        d[(t - k) % n] += 0.5
        return d

    centres = poses[:, :3, 3]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    k, hit = next((k, h) for k in range(5, n) if 0.2 <= (h := _hits(dist, k)).mean() <= 0.8)

    ns: dict = {"image_descriptor": image_descriptor, "cloud_descriptor": cloud_descriptor}
    code = _quickstart().replace('"kitti.zarr"', repr(str(prep_store))).replace("print(", "_ = (")
    exec(compile(code, "README quickstart", "exec"), ns)

    has_positive = ((dist <= 10.0) & ~np.eye(n, dtype=bool)).any(axis=1)
    got = ns["result"]["recall"]
    assert got[1] == pytest.approx(hit[has_positive].mean())


def _hits(dist: np.ndarray, k: int) -> np.ndarray:
    """Whether query t's top-1, cloud t + k (mod N), lies within 10 m of it."""
    n = len(dist)
    return np.array([dist[t, (t + k) % n] <= 10.0 for t in range(n)])
