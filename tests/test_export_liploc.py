"""`xmodal-export liploc` + `kitti_xmodal.data.liploc.LipLocDataset`: LIP-Loc's own inputs, checked
against a re-implementation of its KITTI loader's evaluation path (raw image_2 PNG and velodyne
bin -> camera_image / lidar_image tensors), written from its description."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import overlapnet_reference as onr
import pytest
import torch
from PIL import Image

from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.testing.fixtures import write_sequence

REPO = Path(__file__).resolve().parents[1]
IMAGENET = (np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225]))


def _loader_item(seq_dir: Path, frame: int, crop: bool = True) -> dict[str, torch.Tensor]:
    """LIP-Loc's item: cv2 BGR read -> RGB; the range image as OverlapNet projects it, through
    PIL's 8-bit 'L' image of uint8(r * 5.1), three channels, the top 32 rows of the middle third;
    both resized to 224² (bilinear) and normalised with ImageNet's statistics."""
    bgr = cv2.imread(str(seq_dir / "image_2" / f"{frame:06d}.png"))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    pts = np.fromfile(seq_dir / "velodyne" / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)
    rng = onr.project(pts)[0]
    with np.errstate(invalid="ignore"):
        l8 = np.asarray(Image.fromarray((rng * 5.1).astype(np.int64).astype(np.uint8), "L"))
    lidar = np.stack((l8,) * 3, axis=-1)
    if crop:
        w3 = lidar.shape[1] // 3
        lidar = lidar[0:32, w3 : w3 * 2, :]

    def prep(img):
        img = cv2.resize(img, (224, 224), interpolation=cv2.INTER_LINEAR).astype(np.float64)
        out = (img / 255.0 - IMAGENET[0]) / IMAGENET[1]
        return torch.tensor(out).permute(2, 0, 1).float()

    return {"camera_image": prep(rgb), "lidar_image": prep(lidar)}


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = tmp_path_factory.mktemp("kitti")
    write_sequence(r, "00", n=4, seed=2, image_size=(376, 1241), rays=(64, 900))
    return r


@pytest.fixture(scope="module")
def store(root, tmp_path_factory) -> Path:
    return prepare(root, ["00"], tmp_path_factory.mktemp("st") / "s.zarr", options=PrepOptions(progress=False)).store


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "kitti_xmodal.cli.export", *map(str, args)], capture_output=True, text=True, env=env
    )


def test_items_equal_liplocs_loader(store, root, tmp_path):
    from kitti_xmodal.data.liploc import LipLocDataset
    from kitti_xmodal.store import open_store

    r = _cli("liploc", store, "--seq", "00", "--root", root, "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    ds = LipLocDataset(tmp_path / "00")
    q = open_store(store)["00"]
    assert len(ds) == q.n_frames == 4
    for i in range(len(ds)):
        item, want = ds[i], _loader_item(root / "sequences" / "00", int(ds.frame_ids[i]))
        for key in ("camera_image", "lidar_image"):
            assert item[key].shape == (3, 224, 224) and item[key].dtype == torch.float32
            torch.testing.assert_close(item[key], want[key], rtol=0, atol=1e-5)
        np.testing.assert_array_equal(item["pose"].numpy(), q["pose"][i])
    # The empty pixels of the range crop are LIP-Loc's 251, the rest uint8(r * 5.1) below 255.
    crop = np.load(tmp_path / "00" / "lidar.npy")
    assert crop.dtype == np.uint8 and crop.shape == (4, 224, 224, 3)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2, num_workers=0)))
    assert batch["camera_image"].shape == (2, 3, 224, 224)


def test_range_u8_values_and_no_crop(root, tmp_path):
    from kitti_xmodal.export.liploc import range_image_u8

    pts = np.fromfile(root / "sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    rng = onr.project(pts)[0]
    full = range_image_u8(pts, crop=False)
    assert full.shape == (64, 900, 3)
    np.testing.assert_array_equal(full[..., 0][rng < 0], 251)
    np.testing.assert_array_equal(full[..., 0][rng > 0], np.floor(rng[rng > 0] * np.float32(5.1)))
    np.testing.assert_array_equal(range_image_u8(pts), full[:32, 300:600])


def test_transform_hook_and_bad_folder(store, root, tmp_path):
    from kitti_xmodal.data.liploc import LipLocDataset
    from kitti_xmodal.errors import InputError

    assert _cli("liploc", store, "--seq", "00", "--root", root, "--out", tmp_path, "--no-crop").returncode == 0
    ds = LipLocDataset(tmp_path / "00", transform=lambda it: {**it, "lidar_image": it["lidar_image"] * 0})
    assert float(ds[0]["lidar_image"].abs().sum()) == 0.0
    want = _loader_item(root / "sequences" / "00", 0, crop=False)["lidar_image"]
    torch.testing.assert_close(LipLocDataset(tmp_path / "00")[0]["lidar_image"], want, rtol=0, atol=1e-5)
    with pytest.raises(InputError, match="liploc.json"):
        LipLocDataset(tmp_path)
    again = _cli("liploc", store, "--seq", "00", "--root", root, "--out", tmp_path)
    assert again.returncode == 2 and "--overwrite" in again.stderr
