"""`_Stages`: runs a demo's stages in order, times them, and reuses a finished one whose settings
(and whose inputs' settings) are unchanged.

Every stage writes into its own folder of the demo's OUT and leaves a stamp holding the settings
it ran with; a rerun with the same settings reuses finished stages (their time is then reported
as reused), a stage whose settings (or whose inputs' settings) changed runs again, so a stale
town can never be mixed into a new report.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path


def _cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (the prep workers): on a shared
    machine, wall time says more about the neighbours than about the demo."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class _Stages:
    """Times the stages, prints progress, and reuses a finished stage whose settings are unchanged.

    A stage's key holds its own settings and the keys of the stages it depends on, so a change
    upstream (say, more training frames) re-runs everything downstream of it and nothing else.
    """

    def __init__(self, out: Path, progress: bool):
        self.out, self.progress = out, progress
        self.times: dict[str, tuple[float, bool]] = {}
        self.cpu: dict[str, float] = {}
        self.keys: dict[str, str] = {}
        from rich.console import Console

        self.console = Console(stderr=True, quiet=not progress)
        self.t_start = time.perf_counter()

    def run(self, name: str, title: str, settings: dict, fn, folder: Path, deps: tuple[str, ...] = ()) -> None:
        """Run ``fn`` (which writes ``folder``) as stage ``name``, or reuse it when its stamp holds
        these ``settings`` and the keys of the stages ``deps`` it reads."""
        stamp = self.out / ".stages" / f"{name}.json"
        key = json.dumps({"settings": settings, "after": {d: self.keys[d] for d in deps}}, sort_keys=True, default=str)
        self.keys[name] = key
        if stamp.exists() and stamp.read_text() == key:
            self.console.print(f"[bold cyan]▶ {title}[/]: reused (finished earlier with the same settings)")
            self.times[name] = (0.0, True)
            return
        if stamp.exists():
            self.console.print(f"[yellow]settings of stage {name!r} changed: running it again[/]")
            stamp.unlink()
        if folder.exists():  # an interrupted or outdated stage starts again from scratch
            shutil.rmtree(folder) if folder.is_dir() else folder.unlink()
        self.console.rule(f"[bold cyan]{title}")
        t0, c0 = time.perf_counter(), _cpu_seconds()
        fn()
        dt = time.perf_counter() - t0
        self.times[name] = (dt, False)
        self.cpu[name] = _cpu_seconds() - c0
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(key)  # written last: a stage without its stamp is unfinished
        self.console.print(f"[green]✓ {title}[/] in {dt:.1f} s (total {time.perf_counter() - self.t_start:.0f} s)")
