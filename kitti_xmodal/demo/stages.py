"""The demo's stages and `DEMO_STAGES`, the list `run_demo` walks.

A stage is a function of the run (`DemoRun`) and its step label ("3/6"); it hands its work to
`_Stages.run` under a name, the settings it runs with and the stages it reads. The training
stages and the held-out town's synthesis are shared with the KITTI-360 demo (`.kitti360`): the
same names, settings and dependencies, so that one OUT serves both.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import DemoConfig
from .routes import _write_poses, held_out_route
from .runner import _Stages

__all__ = ["DEMO_STAGES", "DemoRun", "Stage"]


@dataclass
class DemoRun:
    """What the stages of one demo run share: the stage runner, the settings, OUT, and the
    evaluation's results (filled by the evaluation stage)."""

    st: _Stages
    cfg: DemoConfig
    out: Path
    progress: bool
    results: dict[str, Any] = field(default_factory=dict)

    @property
    def train_root(self) -> Path:
        return self.out / "towns" / "train"

    @property
    def train_store(self) -> Path:
        return self.out / "stores" / "train.zarr"

    @property
    def run_dir(self) -> Path:
        return self.out / "run"

    @property
    def route_file(self) -> Path:
        return self.out / "routes" / "held_out_route.txt"

    def model_specs(self) -> list[str]:
        """The evaluated models: the trained checkpoint and the untrained weights of its preset."""
        return [f"trained-{self.cfg.preset}={self.run_dir / 'last.pt'}", f"untrained:{self.cfg.preset}"]


#: A stage: called with the run and its step label.
Stage = Callable[[DemoRun, str], None]


def _prepare_store(root: Path, seqs: Sequence[str], store: Path, config, workers: int, progress: bool, layout: str):
    """The one call of `prepare` in the demo (both layouts)."""
    from ..prep import PrepOptions, prepare

    options = PrepOptions(workers=workers, progress=progress, layout=layout)
    return prepare(root, seqs, store, config=config, options=options).store


def prep_stage(
    run: DemoRun, name: str, title: str, towns: tuple[Path, Sequence[str], str], store: Path, **options
) -> None:
    """Prepare ``store`` with the default `PrepConfig` from ``towns`` (root, sequences, and the
    stage that wrote them); ``options``: ``layout`` (default "kitti") and ``stamp`` (more
    settings its stamp must hold)."""
    from ..config import PrepConfig

    (root, seqs, after), prep_cfg = towns, PrepConfig()
    layout = options.get("layout", "kitti")
    run.st.run(
        name,
        title,
        {"config": prep_cfg.to_dict(), "workers": run.cfg.workers, **options.get("stamp", {})},
        lambda: _prepare_store(root, seqs, store, prep_cfg, run.cfg.workers, run.progress, layout),
        store,
        deps=(after,),
    )


# ----------------------------------------------------------------------------- shared stages


def synth_train(run: DemoRun, step: str) -> None:
    """The training towns: sequences 00, 01, ... of one KITTI-layout folder, seeds train_seed, +1, ..."""
    from ..synth.routes import default_route, drive_route, with_attitude

    cfg, root = run.cfg, run.train_root

    def work():
        from ..synth import generate_towns

        towns = []
        for seq, seed, attitude in zip(cfg.train_seqs, cfg.train_seeds, cfg.train_attitudes):
            route = None
            if cfg.train_route == "drive" or attitude:
                poses = (
                    drive_route(cfg.train_frames, seed=seed, step=cfg.train_step)
                    if cfg.train_route == "drive"
                    else default_route(cfg.train_frames)
                )
                poses = with_attitude(poses, seed, attitude)
                # the poses file stays beside the town, to rerun xmodal-synth on it
                route = _write_poses(root / "routes" / f"{seq}.txt", poses)
            towns.append({"seq": seq, "frames": cfg.train_frames, "seed": seed, "trajectory": route, "overwrite": True})
        # whole towns in parallel: a short town's frames spread over processes gain nothing
        generate_towns(root, towns, workers=cfg.workers, progress=run.progress)

    settings = {"towns": cfg.train_towns, "frames": cfg.train_frames, "seed": cfg.train_seed}
    if cfg.train_route != "default":
        settings.update(route=cfg.train_route, step=cfg.train_step)
    if any(cfg.train_attitudes):
        settings.update(attitudes=cfg.train_attitudes)
    title = f"{step} synthesise {cfg.train_towns} training town(s) ({cfg.train_frames} frames each, {cfg.towns_text()})"
    run.st.run("synth_train", title, settings, work, root)


def prep_train(run: DemoRun, step: str, title: str = "prepare the training store") -> None:
    """The training store, one group per training town."""
    towns = (run.train_root, run.cfg.train_seqs, "synth_train")
    prep_stage(run, "prep_train", f"{step} {title}", towns, run.train_store)


def _train(run: DemoRun, out_dir: Path, model_cfg, train_cfg) -> Path:
    """One training run of the demo: in ``train_processes`` one-thread processes (DDP), or here."""
    from ..train.processes import train_processes

    return train_processes(
        run.train_store, out_dir, model_cfg, train_cfg, run.cfg.train_processes, progress=run.progress
    )


def train_model(run: DemoRun, step: str) -> None:
    """The preset trained with the demo's recipe (`DemoConfig.train_configs`) into OUT/run."""
    cfg = run.cfg
    model_cfg, train_cfg = cfg.train_configs()
    run.st.run(
        "train",
        f"{step} train the {cfg.preset!r} preset ({cfg.steps} steps of {cfg.batch_text()})",
        {"model": model_cfg.to_dict(), "train": train_cfg.to_dict(), "processes": cfg.train_processes},
        lambda: _train(run, run.run_dir, model_cfg, train_cfg),
        run.run_dir,
        deps=("prep_train",),
    )


def synth_held_out(run: DemoRun, name: str, title: str, root: Path, seq: str, settings: dict, **layout) -> None:
    """The held-out town on `held_out_route` (with test_attitude's hills) with seed test_seed (its poses in OUT/routes);
    ``layout``: `generate`'s layout arguments (the KITTI-360 drive's)."""
    cfg = run.cfg
    if cfg.test_attitude:
        settings = {**settings, "attitude": cfg.test_attitude}

    def work():
        from ..synth import generate
        from ..synth.routes import with_attitude

        _write_poses(run.route_file, with_attitude(held_out_route(cfg.test_frames), cfg.test_seed, cfg.test_attitude))
        generate(
            root,
            seq=seq,
            frames=cfg.test_frames,
            seed=cfg.test_seed,
            trajectory=run.route_file,
            progress=run.progress,
            overwrite=True,
            workers=cfg.workers,
            **layout,
        )

    run.st.run(name, title, settings, work, root)


def run_evaluation(run: DemoRun, name: str, title: str, settings: dict, deps: tuple, eval_dir: Path, **task) -> None:
    """`evaluate` as stage ``name`` into ``eval_dir``; ``task``: its ``store``, ``seq``, ``specs``
    and ``config``. The results land in ``run.results`` (a reused stage's from its results.json)."""
    from ..eval import evaluate

    def work():
        what = (task["store"], task["seq"], task["specs"], eval_dir, task["config"])
        run.results.update(evaluate(*what, progress=run.progress))

    run.st.run(name, title, settings, work, eval_dir, deps=deps)
    if not run.results:
        run.results.update(json.loads((eval_dir / "results.json").read_text()))


# ----------------------------------------------------------------------------- the main demo's own


def synth_test(run: DemoRun, step: str) -> None:
    """The held-out test town, sequence test_seq of its own KITTI-layout folder."""
    cfg = run.cfg
    synth_held_out(
        run,
        "synth_test",
        f"{step} synthesise the held-out test town ({cfg.test_frames} frames, seed {cfg.test_seed}, another route)",
        run.out / "towns" / "test",
        cfg.test_seq,
        {"frames": cfg.test_frames, "seed": cfg.test_seed, "seq": cfg.test_seq},
    )


def prep_test(run: DemoRun, step: str) -> None:
    """The test store."""
    prep_stage(
        run,
        "prep_test",
        f"{step} prepare the test store",
        (run.out / "towns" / "test", [run.cfg.test_seq], "synth_test"),
        run.out / "stores" / "test.zarr",
    )


def train_extra_runs(run: DemoRun, step: str) -> None:
    """Each ablation, and the baseline of ``compare``, trained like the model into OUT/run-NAME."""
    cfg = run.cfg
    for name in cfg.extra_runs:
        a_model, a_train = cfg.train_configs(name)
        a_dir = run.out / f"run-{name}"
        run.st.run(
            f"train_{name}",
            f"{step} train the ablation {name!r} ({cfg.steps} steps)",
            {"model": a_model.to_dict(), "train": a_train.to_dict(), "processes": cfg.train_processes},
            lambda a_model=a_model, a_train=a_train, a_dir=a_dir: _train(run, a_dir, a_model, a_train),
            a_dir,
            deps=("prep_train",),
        )


def evaluate_held_out(run: DemoRun, step: str) -> None:
    """Trained, untrained and extra runs on the held-out town, with and without random yaw."""
    cfg = run.cfg
    specs = run.model_specs() + [f"{name}={run.out / f'run-{name}' / 'last.pt'}" for name in cfg.extra_runs]
    settings = {
        "view_stride": cfg.view_stride,
        "seed": cfg.seed,
        "batch": cfg.eval_batch,
        "threshold": cfg.threshold,
        "specs": specs,
    }
    run_evaluation(
        run,
        "eval",
        f"{step} evaluate on the held-out town (trained vs untrained, with and without random yaw)",
        settings,
        ("prep_test", "train", *(f"train_{a}" for a in cfg.extra_runs)),
        run.out / "eval",
        store=run.out / "stores" / "test.zarr",
        seq=cfg.test_seq,
        specs=specs,
        config=cfg.eval_config(),
    )


#: The main demo, in order: (step label, stage).
DEMO_STAGES: tuple[tuple[str, Stage], ...] = (
    ("1/6", synth_train),
    ("2/6", synth_test),
    ("3/6", prep_train),
    ("4/6", prep_test),
    ("5/6", train_model),
    ("5b/6", train_extra_runs),
    ("6/6", evaluate_held_out),
)
