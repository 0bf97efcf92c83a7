"""`run_demo`: the main demo's stages (`DEMO_STAGES`) in order, then its report."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from .config import DemoConfig
from .report import plot_loss, write_report
from .runner import _Stages
from .stages import DEMO_STAGES, DemoRun

__all__ = ["run_demo"]


def run_demo(
    out: str | Path = "demo_out",
    config: DemoConfig | None = None,
    quick: bool = False,
    fresh: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the whole demonstration into ``out``; returns a summary (also in ``out/summary.json``).

    Args:
        config: frame counts, steps and seeds (``DemoConfig``); default the full demo, or
            ``DemoConfig.quick()`` with ``quick=True``.
        fresh: delete ``out`` first.
    """
    import torch

    cfg = config or (DemoConfig.quick() if quick else DemoConfig())
    out = Path(out)
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    st = _Stages(out, progress)
    t_all = time.perf_counter()
    st.console.print(f"[bold]kitti-xmodal demo[/] -> {out}  ({json.dumps(cfg.to_dict())})")
    run = DemoRun(st, cfg, out, progress)
    for step, stage in DEMO_STAGES:
        stage(run, step)

    loss_png = plot_loss(run.run_dir / "log.csv", out / "loss.png")
    total = time.perf_counter() - t_all
    threads = torch.get_num_threads()
    summary = write_report(out, cfg, run.results, st.times, total, cfg.test_seq, loss_png, threads, st.cpu)
    st.console.rule("[bold green]done")
    st.console.print(f"report: {out / 'report.md'}  ({total:.0f} s in all)")
    tr, un = summary["trained"], summary["untrained"]
    st.console.print(
        f"held-out town: trained R@1 {100 * tr['R@1']:.1f}%  vs  untrained {100 * un['R@1']:.1f}%  "
        f"(random ranking {100 * summary['chance']['R@1']:.1f}%)"
    )
    return summary
