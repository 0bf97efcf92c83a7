"""Shared fixtures: real KITTI samples (skipped where ../shared is absent) and small synthetic sequences."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")
# Triton decorates its own library functions when it is first imported, in the mode
# TRITON_INTERPRET says then: a test that imports triton before the interpreter tests set the
# variable (any test file, in any order under xdist) would leave those functions compiled-only.
# Without a CUDA device only the interpreter can run them, so the whole test run uses it.
if "TRITON_INTERPRET" not in os.environ:
    import torch

    if not torch.cuda.is_available():
        os.environ["TRITON_INTERPRET"] = "1"

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("XMODAL_SHARED", REPO.parent / "shared"))
KITTI_SAMPLES = SHARED / "kitti-samples"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(
            f"real KITTI samples not found at {path}: they ship only beside the project's own checkout "
            f"(../shared/kitti-samples); set XMODAL_SHARED=/path/to/shared to run these tests"
        )
    return path


@pytest.fixture
def one_torch_thread():
    """Small tensors: torch's intra-op threads only contend on a 2-core machine running 2 test processes."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def kitti_samples() -> Path:
    return _need(KITTI_SAMPLES)


@pytest.fixture(scope="session")
def kitti_raw_drive(kitti_samples) -> Path:
    return _need(kitti_samples / "raw" / "2011_09_26")


@pytest.fixture(scope="session")
def kitti_odometry(kitti_samples) -> Path:
    return _need(kitti_samples / "odometry")


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A small synthetic KITTI-format sequence "00" (default route with a revisit), made once per test process."""
    from kitti_xmodal.synth import generate

    root = tmp_path_factory.mktemp("synth")
    generate(root, seq="00", frames=60, seed=7, progress=False)
    return root


@pytest.fixture(scope="session")
def prep_store(synth_root, tmp_path_factory) -> Path:
    """A label store prepared from `synth_root` with default settings (the current format version)."""
    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.prep import PrepOptions, prepare

    out = tmp_path_factory.mktemp("store") / "synth.zarr"
    prepare(synth_root, seqs=["00"], out=out, config=PrepConfig(), options=PrepOptions(workers=1, progress=False))
    return out
