"""The end-to-end demonstration behind `make demo` / `xmodal-demo`.

    synthesise several small training towns and a longer held-out test town (other seeds, other route)
      -> prepare both label stores -> train the `tiny` preset on the training towns
      -> evaluate trained and untrained weights on the held-out town, with and without random yaw
      -> DEMO_OUT/report.md (table, recall plot, retrieval examples, loss curve, stage times)

With ``compare`` (``xmodal-demo --compare``) the LIP-Loc-style single-view baseline
(`kitti_xmodal.model.liploc`) is trained too, on the same store with the same steps and seed,
and the report gains the paper's Table II on these towns: both methods' recall with and without
random yaw.

Every stage writes into its own folder of ``out`` and leaves a stamp holding the settings it ran
with; a rerun with the same settings reuses finished stages (their time is then reported as
reused), a stage whose settings (or whose inputs' settings) changed runs again, so a stale town
can never be mixed into a new report.

Towns: the training towns are sequences 00, 01, ... of one KITTI-layout folder, one seed each
(seeds train_seed, train_seed + 1, ...), so each has its own buildings, cars and light. Many
small towns teach more than one long town of the same frame count: a model trained on one town
learns that town (docs/experiments.md, E3-E4). Because the towns are different places,
training counts every other town's clouds as far negatives (``loss_distinct_sequences``), which
would be wrong for real KITTI. The test town is longer than a training town so that the random
ranking's recall stays low: in a 200-frame town a fifth of all clouds lie within 10 m of a query,
and random lists already reach R@10 near 90%.

Routes: the training towns follow the synthesiser's default route (out along a street, U-turn,
back in the other lane; a block loop first when it is long enough). The test town follows a
route built here: a straight, a left-hand bend onto a second street, a U-turn and back. So the
test places differ from the training places both in what stands there (seed) and in the shape of
the road.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DemoConfig", "ABLATIONS", "run_demo", "held_out_route"]


#: name -> (model overrides, training overrides). "single-360": one global descriptor per cloud
#: (a view as wide as the range image, so no multi-view matching); "no-geoc": vanilla NetVLAD
#: (no geometric compensation branch); "cnn": the CNN backbone of Table VI instead of VMamba;
#: "liploc": the single-view LIP-Loc-style baseline (its cloud crop stays at the forward camera
#: columns, so it trains without the yaw roll; batch 32 of its cheap items, no splicing, no cloud
#: memory; every other setting as for the main model).
ABLATIONS: dict[str, tuple[list[str], list[str]]] = {
    "single-360": ([], ["view_width=900", "view_stride=900"]),
    "no-geoc": (["geo_compensation=false"], []),
    "cnn": (["backbone=cnn"], []),
    # its items are one image and one cloud crop: 32 of them cost about half a main step of 4
    # (benchmarks/bench_liploc_step.py), and InfoNCE needs the negatives; its labels need one
    # position per item, so no splicing
    "liploc": (["method=liploc"], ["yaw_roll=false", "splice=0", "batch_size=32", "memory_size=0"]),
}
#: The baseline `compare` trains next to the main model.
COMPARE_BASELINE = "liploc"


@dataclass(frozen=True)
class DemoConfig:
    train_towns: int = 6
    train_frames: int = 80  # per training town
    test_frames: int = 600
    train_seed: int = 11  # town i has seed train_seed + i
    # "default": the synthesiser's out-and-back route at 1 m a frame (each place twice, both ways);
    # "drive": each training town a one-way drive (`synth.routes.drive_route`) at train_step m a
    # frame, 4.7x the distinct 10 m places for the same frames (E16)
    train_route: str = "default"
    train_step: float = 2.0
    test_seed: int = 29  # another town: other buildings, colours, lighting
    preset: str = "tiny"
    # The 15 minutes must hold on the slower of the two 2-core machines measured (an AMD EPYC takes
    # about 1.5x an Intel Xeon's CPU time for the same steps): 1100 steps, where 2000 fitted the Xeon
    # alone (docs/experiments.md, E10 and E13). E16's recipe (one-way drives, the cloud memory, a
    # cosine, the stem grid, 1400 steps) fell to the random ranking, so the demo keeps E13's.
    steps: int = 1100
    batch_size: int = 4
    lr: float = 3e-4  # 3x the paper's: a few hundred steps instead of tens of epochs (1e-3 collapsed fastest)
    # Settings measured to keep the descriptors from collapsing in a short CPU run (the paper's
    # λ and margins were tuned for long GPU training): a softer circle-loss scale, the other
    # batch items' far clouds as extra view negatives, and random yaw rolls of the training
    # clouds, which take away the "positives face forward" shortcut. Splicing 80% of the items
    # from two frames keeps the image branch from recognising whole training images; it is the
    # one augmentation that raised held-out R@5 and R@10 over three training seeds on two test
    # towns (docs/experiments.md, E8). With splicing, more steps help, and the weights' moving
    # average (decay 0.995, about the last 200 steps) evens out how far the held-out recall
    # swings from one checkpoint to the next. Steps are what the 15 minutes buy, so the paper's
    # random far cloud t3 is not encoded (loss_scene=false): the other batch items' clouds, far
    # from each image or in another town, are its far negatives already, and a step costs 0.22 s
    # instead of 0.31. At equal time (2000 steps against 1400) that was better on both test towns
    # for both training seeds. The store is preloaded: a spliced item reads two frames, 3 ms
    # from memory against 30 ms from single-row zarr chunks.
    # `tiny` runs xNetVLAD on the stem grid by default (docs/paper-notes.md §17); the demo's recipe
    # was measured on input pixels, and no run has shown the stem grid learns as well (E16).
    model_set: tuple = (
        "loss_scale=8",
        "loss_batch_negatives=true",
        "loss_distinct_sequences=true",
        "loss_scene=false",
        "head_grid=pixel",
    )
    train_set: tuple = ("yaw_roll=true", "splice=0.8", "preload=true", "ema_decay=0.995")
    n_s: int = 256
    eval_batch: int = 16
    view_stride: int = 30
    seed: int = 0
    workers: int = 2  # processes for xmodal-synth and the xmodal-prep pool (same output for any count)
    threshold: float = 10.0
    # Baselines of the paper's Tables IV-VI, each trained like the main model and evaluated in
    # the same table (each costs one more training run): any of ABLATIONS.
    ablations: tuple = ()
    # Train the single-view baseline too and report the paper's Table II (with and without random yaw).
    compare: bool = False

    def __post_init__(self):
        if self.train_route not in ("drive", "default"):
            raise ValueError(f"train_route must be 'drive' or 'default', got {self.train_route!r}")
        if self.train_towns < 1:
            raise ValueError(f"train_towns must be at least 1, got {self.train_towns}")
        if self.test_seed in self.train_seeds:
            raise ValueError(
                f"test_seed {self.test_seed} is also a training town's seed: the test town would not be held out"
            )
        unknown = set(self.ablations) - set(ABLATIONS)
        if unknown:
            raise ValueError(f"unknown ablation(s) {sorted(unknown)}; choose from {sorted(ABLATIONS)}")

    @property
    def extra_runs(self) -> tuple[str, ...]:
        """The ablations, and the baseline of `compare`, each trained once (in this order)."""
        runs = tuple(self.ablations)
        return runs + (COMPARE_BASELINE,) if self.compare and COMPARE_BASELINE not in runs else runs

    @property
    def train_seeds(self) -> list[int]:
        return [self.train_seed + i for i in range(self.train_towns)]

    @property
    def train_seqs(self) -> list[str]:
        return [f"{i:02d}" for i in range(self.train_towns)]

    @property
    def test_seq(self) -> str:
        """The number after the training towns', so that no two towns share a sequence name."""
        return f"{self.train_towns:02d}"

    def towns_text(self) -> str:
        seqs, seeds = self.train_seqs, self.train_seeds
        if len(seqs) == 1:
            return f"sequence {seqs[0]}, seed {seeds[0]}"
        return f"sequences {seqs[0]}-{seqs[-1]}, seeds {seeds[0]}-{seeds[-1]}"

    @classmethod
    def quick(cls) -> DemoConfig:
        """A smoke run (tests): tiny towns, a handful of steps; the numbers mean nothing."""
        # 64 frames: the shortest default route with clouds more than 20 m apart (the far negatives).
        return cls(
            train_towns=2, train_frames=64, test_frames=30, steps=4, batch_size=2, n_s=64, eval_batch=8, workers=1
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def train_arguments(self, ablation: str | None = None) -> tuple[str, list[str], int]:
        """(preset, --set assignments, --steps) of the training run: what `xmodal-train` would be given.

        With ``ablation`` (one of ABLATIONS), its overrides come last.
        """
        sets = [f"model.{a}" for a in self.model_set]
        sets += [
            f"train.batch_size={self.batch_size}",
            f"train.lr={self.lr!r}",
            f"train.n_s={self.n_s}",
            f"train.seed={self.seed}",
            f"train.ckpt_every={max(1, self.steps)}",
        ]
        sets += [f"train.{a}" for a in self.train_set]
        if ablation is not None:
            m_set, t_set = ABLATIONS[ablation]
            sets += [f"model.{a}" for a in m_set] + [f"train.{a}" for a in t_set]
        return self.preset, sets, self.steps

    def train_configs(self, ablation: str | None = None):
        """(ModelConfig, TrainConfig) of the training run, resolved as `xmodal-train` resolves them."""
        from .train import config as train_config

        preset, sets, steps = self.train_arguments(ablation)
        return train_config.resolve_configs(preset, None, sets, steps=steps)

    def eval_config(self):
        """The evaluation settings: the test stride, random yaw on, this seed, batch and threshold."""
        from .eval.config import EvalConfig

        return EvalConfig(
            view_stride=self.view_stride,
            random_yaw=True,
            seed=self.seed,
            batch=self.eval_batch,
            threshold=self.threshold,
        )


# ----------------------------------------------------------------------------- the test route


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def held_out_route(frames: int, lane: float = 3.5, step: float = 1.0) -> np.ndarray:
    """(frames, 4, 4) KITTI camera-0 poses T_W_C0: straight, 90° left bend, straight, U-turn, and
    back the same way in the other lane.

    KITTI's world frame is camera 0 at frame 0: x right, y down, z forward, so driving is motion
    in the x-z plane and a heading ψ (from +z towards +x) is the rotation R_y(ψ); a left turn
    lowers ψ. The way back runs one lane (``lane`` m) to the left of the way out (right-hand
    traffic, like the synthesiser's own route), through a half circle of radius lane / 2 at 0.4 m
    per frame.
    """
    if frames < 8:
        raise ValueError(f"the test route needs at least 8 frames, got {frames}")
    r_u = lane / 2
    u_frames = int(np.ceil(np.pi * r_u / 0.4))
    out_len = max(4.0, (frames - u_frames) / 2 * step)
    straight1, bend, straight2 = 0.5 * out_len, 0.2 * out_len, 0.3 * out_len
    r_bend = bend / (np.pi / 2)
    pts: list[tuple[np.ndarray, float]] = []
    p, psi = np.zeros(2), 0.0  # (x, z), heading

    def fwd(psi):
        return np.array([np.sin(psi), np.cos(psi)])

    def drive(length, ds, curvature):
        nonlocal p, psi
        s = 0.0
        while s < length - 1e-9 and len(pts) < frames:
            pts.append((p.copy(), psi))
            d = min(ds, length - s)
            if curvature == 0:
                p = p + d * fwd(psi)
            else:  # exact arc: chord along the mean heading
                dpsi = d * curvature
                chord = 2.0 / curvature * np.sin(dpsi / 2) if abs(curvature) > 1e-12 else d
                p = p + abs(chord) * fwd(psi + dpsi / 2)
                psi = psi + dpsi
            s += d

    drive(straight1, step, 0.0)
    drive(bend, step, -1.0 / r_bend)  # left
    drive(straight2, step, 0.0)
    drive(np.pi * r_u, 0.4, -1.0 / r_u)  # U-turn to the left, into the oncoming lane
    drive(straight2, step, 0.0)
    r_back = r_bend - lane  # the way back takes the bend on its inside lane, turning right
    if r_back > 1.0:
        drive(r_back * np.pi / 2, step, 1.0 / r_back)
    drive(1e9, step, 0.0)
    T = np.tile(np.eye(4), (frames, 1, 1))
    for k, (pk, pk_psi) in enumerate(pts):
        T[k, :3, :3] = _rot_y(pk_psi)
        T[k, :3, 3] = [pk[0], 0.0, pk[1]]
    return T


def _write_poses(path: Path, T: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, T[:, :3, :].reshape(len(T), 12), fmt="%.9e")
    return path


# ----------------------------------------------------------------------------- stages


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


# The training stages of both demos (`run_demo`, `demo_kitti360.run_kitti360_demo`): one
# definition of each stage's name, settings and dependencies, so that an OUT shares them.
def stage_synth_train(st: _Stages, cfg: DemoConfig, root: Path, progress: bool, step: str) -> None:
    from .synth import generate
    from .synth.routes import drive_route

    def synth_train():
        for seq, seed in zip(cfg.train_seqs, cfg.train_seeds):
            route = None
            if cfg.train_route == "drive":  # the poses file stays beside the town, to rerun xmodal-synth on it
                poses = drive_route(cfg.train_frames, seed=seed, step=cfg.train_step)
                route = _write_poses(root / "routes" / f"{seq}.txt", poses)
            generate(
                root,
                seq=seq,
                frames=cfg.train_frames,
                seed=seed,
                trajectory=route,
                progress=progress,
                overwrite=True,
                workers=cfg.workers,
            )

    settings = {"towns": cfg.train_towns, "frames": cfg.train_frames, "seed": cfg.train_seed}
    if cfg.train_route != "default":
        settings.update(route=cfg.train_route, step=cfg.train_step)
    st.run(
        "synth_train",
        f"{step} synthesise {cfg.train_towns} training town(s) ({cfg.train_frames} frames each, {cfg.towns_text()})",
        settings,
        synth_train,
        root,
    )


def stage_prep_train(st: _Stages, cfg: DemoConfig, root: Path, store: Path, progress: bool, title: str) -> None:
    from .config import PrepConfig
    from .prep import PrepOptions, prepare

    prep_cfg = PrepConfig()
    st.run(
        "prep_train",
        title,
        {"config": prep_cfg.to_dict(), "workers": cfg.workers},
        lambda: prepare(
            root, cfg.train_seqs, store, config=prep_cfg, options=PrepOptions(workers=cfg.workers, progress=progress)
        ),
        store,
        deps=("synth_train",),
    )


def stage_train(st: _Stages, cfg: DemoConfig, store: Path, run_dir: Path, progress: bool, step: str) -> None:
    from .train.loop import train

    model_cfg, train_cfg = cfg.train_configs()
    st.run(
        "train",
        f"{step} train the {cfg.preset!r} preset ({cfg.steps} steps of {cfg.batch_size})",
        {"model": model_cfg.to_dict(), "train": train_cfg.to_dict()},
        lambda: train(store, run_dir, model_cfg, train_cfg, progress=progress),
        run_dir,
        deps=("prep_train",),
    )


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

    from .config import PrepConfig
    from .eval import evaluate
    from .prep import PrepOptions, prepare
    from .synth import generate
    from .train.loop import train

    cfg = config or (DemoConfig.quick() if quick else DemoConfig())
    out = Path(out)
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    st = _Stages(out, progress)
    t_all = time.perf_counter()
    st.console.print(f"[bold]kitti-xmodal demo[/] -> {out}  ({json.dumps(cfg.to_dict())})")

    train_root, test_root = out / "towns" / "train", out / "towns" / "test"
    train_store, test_store = out / "stores" / "train.zarr", out / "stores" / "test.zarr"
    run_dir, eval_dir = out / "run", out / "eval"
    route_file = out / "routes" / "held_out_route.txt"
    test_seq = cfg.test_seq

    stage_synth_train(st, cfg, train_root, progress, "1/6")

    def synth_test():
        _write_poses(route_file, held_out_route(cfg.test_frames))
        generate(
            test_root,
            seq=test_seq,
            frames=cfg.test_frames,
            seed=cfg.test_seed,
            trajectory=route_file,
            progress=progress,
            overwrite=True,
            workers=cfg.workers,
        )

    st.run(
        "synth_test",
        f"2/6 synthesise the held-out test town ({cfg.test_frames} frames, seed {cfg.test_seed}, another route)",
        {"frames": cfg.test_frames, "seed": cfg.test_seed, "seq": test_seq},
        synth_test,
        test_root,
    )
    stage_prep_train(st, cfg, train_root, train_store, progress, "3/6 prepare the training store")
    prep_cfg = PrepConfig()
    st.run(
        "prep_test",
        "4/6 prepare the test store",
        {"config": prep_cfg.to_dict(), "workers": cfg.workers},
        lambda: prepare(
            test_root,
            [test_seq],
            test_store,
            config=prep_cfg,
            options=PrepOptions(workers=cfg.workers, progress=progress),
        ),
        test_store,
        deps=("synth_test",),
    )

    stage_train(st, cfg, train_store, run_dir, progress, "5/6")
    ckpt = run_dir / "last.pt"
    specs = [f"trained-{cfg.preset}={ckpt}", f"untrained:{cfg.preset}"]
    for name in cfg.extra_runs:
        a_model, a_train = cfg.train_configs(name)
        a_dir = out / f"run-{name}"
        st.run(
            f"train_{name}",
            f"5b/6 train the ablation {name!r} ({cfg.steps} steps)",
            {"model": a_model.to_dict(), "train": a_train.to_dict()},
            lambda a_model=a_model, a_train=a_train, a_dir=a_dir: train(
                train_store, a_dir, a_model, a_train, progress=progress
            ),
            a_dir,
            deps=("prep_train",),
        )
        specs.append(f"{name}={a_dir / 'last.pt'}")

    results: dict[str, Any] = {}

    def do_eval():
        results.update(evaluate(test_store, test_seq, specs, eval_dir, cfg.eval_config(), progress=progress))

    st.run(
        "eval",
        "6/6 evaluate on the held-out town (trained vs untrained, with and without random yaw)",
        {
            "view_stride": cfg.view_stride,
            "seed": cfg.seed,
            "batch": cfg.eval_batch,
            "threshold": cfg.threshold,
            "specs": specs,
        },
        do_eval,
        eval_dir,
        deps=("prep_test", "train", *(f"train_{a}" for a in cfg.extra_runs)),
    )
    if not results:
        results.update(json.loads((eval_dir / "results.json").read_text()))

    loss_png = _plot_loss(run_dir / "log.csv", out / "loss.png")
    total = time.perf_counter() - t_all
    summary = _write_report(out, cfg, results, st.times, total, test_seq, loss_png, torch.get_num_threads(), st.cpu)
    st.console.rule("[bold green]done")
    st.console.print(f"report: {out / 'report.md'}  ({total:.0f} s in all)")
    tr, un = summary["trained"], summary["untrained"]
    st.console.print(
        f"held-out town: trained R@1 {100 * tr['R@1']:.1f}%  vs  untrained {100 * un['R@1']:.1f}%  "
        f"(random ranking {100 * summary['chance']['R@1']:.1f}%)"
    )
    return summary


def _plot_loss(log_csv: Path, png: Path) -> Path | None:
    if not log_csv.exists():
        return None
    import csv

    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6.0, 3.2), dpi=110)
    for key in ("total", "pixel", "view"):
        if key in rows[0]:
            ax.plot(steps, [float(r[key]) for r in rows], label=key, lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("training loss (tiny preset, training towns)")
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def _verdict(tr: dict, un: dict, chance: dict) -> str:
    """A plain sentence on whether training helped, with the collapse diagnosis when it did not."""
    t, u = tr["standard"], un["standard"]
    margin = 0.05  # five points of R@1 and of R@5 count as "clearly"
    # Untrained weights can rank below chance (hub clouds), so beating them alone proves little:
    # the bar is the better of the two.
    short = [k for k in ("R@1", "R@5") if t[k] < max(u[k], chance[k]) + margin]
    if not short:
        msg = (
            "**Verdict: the trained model clearly beats the untrained weights and the random ranking on the "
            "held-out town** (by at least 5 points of R@1 and of R@5)."
        )
    else:
        msg = (
            "**Verdict: the trained model does NOT clearly beat the untrained weights and the random ranking "
            f"here** (needed: +5 points of R@1 and R@5 over the better of the two; short at {', '.join(short)})."
        )
    sp = tr.get("descriptor_spread") or {}
    if sp.get("images") is not None and sp["images"] < 1e-3:
        msg += (
            f" Its image descriptors have collapsed (mean cosine distance between different images "
            f"{sp['images']:.2g}, between different clouds' views {sp['views']:.2g}), so its ranking is noise."
        )
    hub = tr.get("hubness") or {}
    if hub.get("top_share") is not None and hub["top_share"] >= 3 * hub["uniform_share"] and t["R@5"] < chance["R@5"]:
        # Recall below the random ranking needs a ranking that favours some clouds: say which.
        msg += (
            f" Its R@5 lies below the random ranking, and a few hub clouds top most lists: the "
            f"{hub['top']} most frequent clouds hold {100 * hub['top_share']:.0f}% of all top-{hub['n']} "
            f"slots (about {100 * hub['uniform_share']:.0f}% if no cloud were favoured), one of them in the "
            f"top {hub['n']} of {100 * hub['max_query_share']:.0f}% of the queries."
        )
    return msg


def comparison_table(by_model: dict, chance: dict, multi: str, single: str) -> tuple[str, str]:
    """(markdown table, sentence) of the paper's Table II on one sequence: the multi-view model
    ``multi`` and the single-view baseline ``single`` (labels of ``by_model``, an evaluate() result
    of one sequence with random yaw), R@1 / R@5 / R@1% with and without random yaw.

    The sentence applies two fixed tests: the single view *collapses* when it beats the random
    ranking's R@1 by 5 points or more without yaw and loses at least half of that margin under
    random yaw; the multi-view model *holds* when its R@1 under random yaw is at most 5 points
    below its R@1 without.
    """
    keys = ("R@1", "R@5", "R@1%")
    lines = [
        "| method | descriptors per cloud | "
        + " | ".join(keys)
        + " | "
        + " | ".join(f"yaw {k}" for k in keys)
        + " | R@1 change under yaw |",
        "|" + "---|" * 9,
    ]
    for label, name in ((multi, "multi-view (the paper's model)"), (single, "single view (LIP-Loc-style)")):
        e = by_model[label]
        st, y = e["standard"], e.get("random_yaw") or {}
        d = None if y.get("R@1") is None else 100 * (y["R@1"] - st["R@1"])
        lines.append(
            f"| {name}: `{label}` | {e['n_views']} | "
            + " | ".join(_pct(st[k]) for k in keys)
            + " | "
            + " | ".join(_pct(y.get(k)) for k in keys)
            + f" | {'–' if d is None else f'{d:+.1f}'} |"
        )
    lines.append(
        "| *random ranking* | – | "
        + " | ".join(_pct(chance[k]) for k in keys)
        + " | "
        + " | ".join(_pct(chance[k]) for k in keys)
        + " | – |"
    )
    m, sv = by_model[multi], by_model[single]
    m0, m1 = m["standard"]["R@1"], (m.get("random_yaw") or {}).get("R@1")
    s0, s1 = sv["standard"]["R@1"], (sv.get("random_yaw") or {}).get("R@1")
    if m1 is None or s1 is None:
        return "\n".join(lines), "Random yaw was not evaluated: no comparison."
    margin = s0 - chance["R@1"]
    collapses = margin >= 0.05 and s1 <= chance["R@1"] + margin / 2
    holds = m1 >= m0 - 0.05
    said = (
        f"R@1 of the single view {100 * s0:.1f}% -> {100 * s1:.1f}% under random yaw, of the multi-view model "
        f"{100 * m0:.1f}% -> {100 * m1:.1f}% (random ranking {100 * chance['R@1']:.1f}%)"
    )
    if collapses and holds:
        verdict = f"**The paper's claim shows here**: the single view collapses under random yaw while multi-view matching holds ({said})."
    elif margin < 0.05:
        verdict = (
            f"**No verdict on the collapse**: the single view does not beat the random ranking by 5 points of R@1 "
            f"even without yaw, so it has nothing to lose ({said})."
        )
    else:
        parts = (
            [] if collapses else ["the single view does not collapse (it keeps more than half its margin over chance)"]
        )
        parts += [] if holds else ["the multi-view model loses more than 5 points of R@1"]
        verdict = f"**The paper's claim does not fully show here**: {' and '.join(parts)} ({said})."
    return "\n".join(lines), verdict


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _machine() -> str:
    from .machine import cpu_name

    cpu = cpu_name()
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cpu}, {n} CPU cores available, Python {platform.python_version()}, {platform.system()}"


def _comparison_section(cfg: DemoConfig, by: dict, chance: dict, trained_label: str) -> list[str]:
    if not cfg.compare:
        return []
    table, verdict = comparison_table(by, chance, trained_label, COMPARE_BASELINE)
    return [
        "## Single view against multi-view under random yaw (the paper's Table II)",
        "",
        f"Both trained on the same store with the same settings, {cfg.steps} steps, seed {cfg.seed} (the single "
        "view without the yaw roll, which would turn its forward crop away from the image), and evaluated on the "
        "held-out town with the stored clouds as they are and with every database cloud rotated by a seeded "
        "random yaw. The single view always encodes the cloud's forward camera columns, so a rotated cloud shows "
        "it another part of the street; the multi-view model compares the image with every view. "
        "Command: `xmodal-demo --compare`.",
        "",
        table,
        "",
        verdict,
        "",
    ]


def _write_report(
    out: Path,
    cfg: DemoConfig,
    results: dict,
    times: dict,
    total: float,
    seq: str,
    loss_png: Path | None,
    threads: int,
    cpu: dict | None = None,
) -> dict[str, Any]:
    from .eval.report import markdown_table

    by = results["sequences"][seq]
    labels = list(by)
    trained_label, untrained_label = labels[0], labels[1]
    tr, un = by[trained_label], by[untrained_label]
    chance = results["chance"][seq]
    names = {
        "synth_train": "synthesise training towns",
        "synth_test": "synthesise test town",
        "prep_train": "prepare training store",
        "prep_test": "prepare test store",
        "train": "train",
        "eval": "evaluate",
        **{f"train_{a}": f"train ablation {a}" for a in ABLATIONS},
    }
    lines = [
        "# kitti-xmodal demo report",
        "",
        f"Machine: {_machine()}; torch {__import__('torch').__version__}, {threads} threads.",
        "",
        f"Training towns: {cfg.train_towns} synthetic {cfg.towns_text()}, "
        f"{cfg.train_frames} frames each, "
        + (
            f"one-way drives at {cfg.train_step:g} m a frame (`towns/train/routes/`). "
            if cfg.train_route == "drive"
            else "the synthesiser's default route. "
        )
        + f"Held-out test town: sequence {seq}, {cfg.test_frames} frames, seed {cfg.test_seed}, "
        "a route with a left-hand bend (see `routes/held_out_route.txt`). "
        f"Model: `{cfg.preset}` preset, {cfg.steps} steps of batch {cfg.batch_size}, lr {cfg.lr:g}.",
        "",
        "## Recall on the held-out town",
        "",
        markdown_table(results),
        f"Trained vs untrained weights: R@1 {100 * tr['standard']['R@1']:.1f}% vs {100 * un['standard']['R@1']:.1f}%, "
        f"R@5 {100 * tr['standard']['R@5']:.1f}% vs {100 * un['standard']['R@5']:.1f}% "
        f"(random ranking: R@1 {100 * chance['R@1']:.1f}%, R@5 {100 * chance['R@5']:.1f}%).",
        "",
        _verdict(tr, un, chance),
        "",
        *_comparison_section(cfg, by, chance, trained_label),
        f"![Recall@N](eval/recall-{seq}.png)",
        "",
        "## Retrieval examples (trained model)",
        "",
        "Each block: the query image, then the range images of its three best clouds, the view that matched "
        "in a white box (title green with ✓ when the cloud lies within the threshold of the query camera; "
        "s: the cosine similarity of the descriptors).",
        "",
        f"![examples, trained](eval/{tr.get('examples_png', '')})",
        "",
        "The same queries with untrained weights:",
        "",
        f"![examples, untrained](eval/{un.get('examples_png', '')})",
        "",
        "## Where the trained model succeeds",
        "",
        "Every query on the route, coloured by the distance to its top-1 cloud (greens within the threshold), "
        "and how those distances spread:",
        "",
        f"![map of the top-1 distances](eval/{tr.get('map_png', '')})",
        f"![top-1 distances](eval/{tr.get('top1_histogram_png', '')})",
        "",
    ]
    if loss_png is not None:
        lines += ["## Training loss", "", "![loss](loss.png)", ""]
    cpu = cpu or {}
    lines += [
        "## Time per stage",
        "",
        "Wall seconds, and CPU seconds of the demo and its worker processes (on a machine shared with other "
        "jobs the wall time grows, the CPU time does not).",
        "",
        "| stage | wall s | CPU s |",
        "|---|---|---|",
    ]
    for k, (dt, reused) in times.items():
        c = cpu.get(k)
        lines.append(
            f"| {names.get(k, k)} | {'reused' if reused else f'{dt:.1f}'} | "
            f"{'–' if reused or c is None else f'{c:.1f}'} |"
        )
    lines += [f"| **total** | **{total:.1f}** | **{sum(cpu.values()):.1f}** |", ""]
    if cfg.extra_runs:
        lines += [
            "Ablations (same training): "
            + "; ".join(
                f"`{a}`: model {ABLATIONS[a][0] or '-'}, training {ABLATIONS[a][1] or '-'}" for a in cfg.extra_runs
            ),
            "",
        ]
    lines += ["Full results: `eval/results.json`; settings: `summary.json`.", ""]
    (out / "report.md").write_text("\n".join(lines))
    summary = {
        "config": cfg.to_dict(),
        "machine": _machine(),
        "total_seconds": total,
        "stage_seconds": {k: (None if r else dt) for k, (dt, r) in times.items()},
        "stage_cpu_seconds": dict(cpu),
        "trained": tr["standard"],
        "untrained": un["standard"],
        "trained_random_yaw": tr.get("random_yaw"),
        "untrained_random_yaw": un.get("random_yaw"),
        "chance": {k: chance[k] for k in ("R@1", "R@5", "R@10", "R@1%")},
    }
    if cfg.compare:
        b = by[COMPARE_BASELINE]
        summary["comparison"] = {
            "single_view": b["standard"],
            "single_view_random_yaw": b.get("random_yaw"),
            "verdict": comparison_table(by, chance, trained_label, COMPARE_BASELINE)[1],
        }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary
