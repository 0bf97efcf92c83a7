"""benchmarks/bench_gpu.py on a machine without a GPU: it says so, writes nothing and exits 0."""

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_gpu_without_a_gpu_exits_0_with_its_message(tmp_path):
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(REPO)}  # hides a GPU where there is one
    out = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "bench_gpu.py"), "--out", str(tmp_path / "b.json")],
        capture_output=True,
        text=True,
        check=False,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "no CUDA GPU found; nothing measured" in out.stdout
    assert list(tmp_path.iterdir()) == []
