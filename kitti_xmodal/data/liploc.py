"""LIP-Loc's training items from an ``xmodal-export liploc`` folder (data_spec.md §8.4).

``LipLocDataset(folder)`` gives, per frame, the dict LIP-Loc's KITTI loader gives its model:
``camera_image`` and ``lidar_image``, (3, 224, 224) float32, normalised with ImageNet's mean and
standard deviation, equal to what its evaluation transform makes of the raw files; plus
``frame_id`` and ``pose`` (T_W_C2) for positives and recall. ``transform`` (a callable on the
item dict) is where LIP-Loc's training-time ``CoarseDropout`` goes.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import InputError
from ..export.liploc import FORMAT, normalised


class LipLocDataset(Dataset):
    """The frames of one exported sequence folder (``OUT/<seq>`` of ``xmodal-export liploc``)."""

    def __init__(self, folder: str | Path, transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None):
        self.folder = Path(folder)
        meta_path = self.folder / "liploc.json"
        if not meta_path.is_file():
            raise InputError(meta_path, "is missing: not an xmodal-export liploc folder")
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("format") != FORMAT:
            raise InputError(meta_path, f"format {self.meta.get('format')!r}, expected {FORMAT!r}")
        self.frame_ids = np.load(self.folder / "frame_id.npy")
        self.poses = np.load(self.folder / "pose.npy")
        self.transform = transform
        self._camera = self._lidar = None

    def _images(self):
        if self._camera is None:  # opened lazily, so each DataLoader worker maps its own
            self._camera = np.load(self.folder / "camera.npy", mmap_mode="r")
            self._lidar = np.load(self.folder / "lidar.npy", mmap_mode="r")
        return self._camera, self._lidar

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_camera": None, "_lidar": None}

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, i: int) -> dict[str, Any]:
        camera, lidar = self._images()
        item = {
            "camera_image": torch.from_numpy(normalised(camera[i])).permute(2, 0, 1).contiguous(),
            "lidar_image": torch.from_numpy(normalised(lidar[i])).permute(2, 0, 1).contiguous(),
            "frame_id": torch.tensor(int(self.frame_ids[i]), dtype=torch.int64),
            "pose": torch.from_numpy(np.asarray(self.poses[i], np.float64)),
        }
        return self.transform(item) if self.transform is not None else item
