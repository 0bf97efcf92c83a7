"""Learning judged with its spread: the demo's recipe trained with several seeds, tested on several towns.

    python benchmarks/bench_learning.py [--out bench_learning_out] [--seeds 0 1] [--steps N]
        [--set FIELD=VALUE ...] [--name NAME]

``--set`` lays `DemoConfig` fields over the demo's recipe (``--set train_route=default``, as
``xmodal-demo --train-route default`` would), to judge a variant with the same spread; stages
whose settings change are built again, the others reused. ``--name`` keeps a variant's runs
apart (OUT/run-NAME-seedS; without it OUT/run-seedS).

Builds (once; reruns reuse finished stages, like the demo) the demo's training store and seven
held-out towns, none of which any training town shares a seed with:
- A: the demo's own test town (its route with its hills, seed 29, its sequence name: the
  synthesiser lights a town by its sequence name, so with sixteen training towns this is sequence 16);
- B: the same route level, seed 31 (other buildings, colours and light on the same road shape);
- C, D, E and F: drives along real KITTI routes (the first frames of ``--real-route``, default the
  KITTI-07 poses beside the project in ../shared, seed 53; of ``--real-route-d``, default
  KITTI-05's, seed 67; of KITTI-00's, seed 71; of KITTI-08's, seed 73), each skipped where its
  poses file is absent. A town on a real route has
  no U-turn and no way back, and its streets bend as a real town's do;
- K: the demo's KITTI-360-layout drive (`xmodal-demo --kitti360`'s: A's route and seed in
  KITTI-360's layout and rig, prepared by `xmodal-prep kitti360`), the paper's Table III.
Then trains the demo's recipe once per seed and evaluates every run on every town (no random
yaw: the demo's report gives that). It prints each run's R@1 / R@5 / R@10, the mean and the range
over the seeds, the random ranking's recall, and whether the mean clears the recall targets
(R@1 >= 40, R@5 >= 65, R@10 >= 75 on towns A and B; above the random ranking at every N up to 25;
on K, Table III's: R@5 at least 10 points above the random ranking), and writes the same into OUT/bench_learning.md and OUT/bench_learning.json. It takes about
(seeds + 1) demos' time: over an hour on a 2-core machine for two seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

TARGETS = {"R@1": 0.40, "R@5": 0.65, "R@10": 0.75}
#: Table III's target on the KITTI-360-layout drive K: R@5 this far above the random ranking.
TABLE3_R5_MARGIN = 0.10
N_MAX = 25
POSES_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "kitti-samples" / "odometry" / "poses"
#: The towns along real KITTI routes: name -> (poses file, seed, sequence name), each skipped where
#: its poses file is absent.
REAL_ROUTES = {
    "C": (POSES_DIR / "07.txt", 53, "07"),
    "D": (POSES_DIR / "05.txt", 67, "05"),
    "E": (POSES_DIR / "00.txt", 71, "00"),
    "F": (POSES_DIR / "08.txt", 73, "08"),
}


def _cpu_name() -> str:
    from kitti_xmodal.machine import cpu_name

    return cpu_name("unknown CPU")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench_learning_out"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the demo's)")
    ap.add_argument("--real-route", type=Path, default=None, help="KITTI poses file of town C (default: KITTI-07's)")
    ap.add_argument("--real-route-d", type=Path, default=None, help="KITTI poses file of town D (default: KITTI-05's)")
    ap.add_argument("--test-frames", type=int, default=None, help="frames of each test town (default: the demo's)")
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a DemoConfig field laid over the demo's recipe (repeatable), e.g. train_route=default",
    )
    ap.add_argument("--name", default="", help="a variant's name: its runs go to OUT/run-NAME-seedS")
    a = ap.parse_args(argv)

    import dataclasses

    from kitti_xmodal.config import PrepConfig, apply_overrides
    from kitti_xmodal.demo import DemoConfig, held_out_route
    from kitti_xmodal.demo.kitti360 import TEST_DRIVE, prep_kitti360, synth_kitti360
    from kitti_xmodal.demo.routes import _write_poses
    from kitti_xmodal.demo.runner import _Stages
    from kitti_xmodal.demo.stages import DemoRun, prep_train, synth_train
    from kitti_xmodal.errors import ConfigError
    from kitti_xmodal.eval import evaluate
    from kitti_xmodal.prep import PrepOptions, prepare
    from kitti_xmodal.synth import generate
    from kitti_xmodal.synth.routes import with_attitude
    from kitti_xmodal.train.processes import train_processes

    base = DemoConfig()
    if a.steps:
        base = dataclasses.replace(base, steps=a.steps)
    try:
        base = apply_overrides(base, a.sets)  # typed by each field, checked by DemoConfig itself
    except ConfigError as e:
        print(f"bench_learning: {e}", file=sys.stderr)
        return 2
    frames = a.test_frames or base.test_frames
    out = a.out
    st = _Stages(out, progress=True)
    root = out / "towns"
    demo = DemoRun(st, base, out, progress=True)  # its training towns: root / "train"
    synth_train(demo, "train towns")
    prep_train(demo, "train", title="store")

    route = _write_poses(out / "routes" / "held_out_route.txt", held_out_route(frames))
    # A drives as the demo's test town does (its hills and attitude); B keeps the level route
    route_a = _write_poses(
        out / "routes" / "held_out_route_a.txt",
        with_attitude(held_out_route(frames), base.test_seed, base.test_attitude),
    )
    # A is the demo's own test town, under its sequence name (the synthesiser lights a town by it);
    # B keeps the name "06" that E17 measured it under.
    towns = {"A": (route_a, base.test_seed, base.test_seq), "B": (route, base.test_seed + 2, "06")}
    for name, given in (("C", a.real_route), ("D", a.real_route_d), ("E", None), ("F", None)):
        poses, seed, seq = REAL_ROUTES[name]
        poses = given or poses
        if poses.is_file():
            towns[name] = (poses, seed, seq)
        else:
            print(f"town {name} skipped: {poses} not found", file=sys.stderr)
    for name, (traj, seed, seq) in towns.items():
        town_root, store = root / name, out / "stores" / f"{name}.zarr"
        st.run(
            f"synth_{name}",
            f"town {name}",
            {"frames": frames, "seed": seed, "route": str(traj)},
            lambda traj=traj, seed=seed, seq=seq, town_root=town_root: generate(
                town_root, seq=seq, frames=frames, seed=seed, trajectory=traj, overwrite=True, workers=base.workers
            ),
            town_root,
        )
        st.run(
            f"prep_{name}",
            f"store {name}",
            {"config": PrepConfig().to_dict()},
            lambda seq=seq, town_root=town_root, store=store: prepare(
                town_root, [seq], store, config=PrepConfig(), options=PrepOptions(workers=base.workers, progress=True)
            ),
            store,
            deps=(f"synth_{name}",),
        )

    # K: the KITTI-360 demo's own stages, so the drive and its store are the demo's
    synth_kitti360(demo, "town K")
    prep_kitti360(demo, "store K")
    evals = {name: (out / "stores" / f"{name}.zarr", seq) for name, (_, _, seq) in towns.items()}
    evals["K"] = (out / "stores" / "test-kitti360.zarr", f"kitti360/{TEST_DRIVE}")

    rows: dict[int, dict[str, dict[str, float]]] = {}
    chance: dict[str, dict[str, float]] = {}
    eval_cfg = dataclasses.replace(base.eval_config(), random_yaw=False)
    tag = f"{a.name}-" if a.name else ""  # a variant's runs and evaluations beside the recipe's
    for seed in a.seeds:
        cfg = dataclasses.replace(base, seed=seed)
        model_cfg, train_cfg = cfg.train_configs()
        run_dir = out / f"run-{tag}seed{seed}"
        st.run(
            f"train_{tag}{seed}",
            f"train, seed {seed}",
            {"model": model_cfg.to_dict(), "train": train_cfg.to_dict(), "processes": cfg.train_processes},
            # as the demo trains: its processes of one torch thread each (DemoConfig.train_processes)
            lambda m=model_cfg, t=train_cfg, d=run_dir: train_processes(
                out / "stores" / "train.zarr", d, m, t, cfg.train_processes
            ),
            run_dir,
            deps=("prep_train",),
        )
        rows[seed] = {}
        for name, (store, seq) in evals.items():
            res = evaluate(
                store,
                seq,
                [f"m={run_dir / 'last.pt'}"],
                out / f"eval-{tag}seed{seed}-{name}",
                eval_cfg,
                progress=False,
            )
            m = res["sequences"][seq]["m"]["standard"]
            rows[seed][name] = {k: m[k] for k in ("R@1", "R@5", "R@10")}
            rows[seed][name]["curve"] = m.get("curve")
            ch = res["chance"][seq]
            chance[name] = {k: ch[k] for k in ("R@1", "R@5", "R@10")}
            chance[name]["curve"] = ch.get("curve")

    text = _report(rows, chance, list(evals), a.seeds, base, _cpu_name(), a.sets)
    print(text)
    (out / "bench_learning.md").write_text(text)
    (out / "bench_learning.json").write_text(json.dumps({"runs": rows, "chance": chance}, indent=2, default=float))
    return 0


def _above_chance(curves: list, chance_curve) -> str:
    """'yes' when the mean curve is above the random ranking's at every N = 1..N_MAX."""
    if not curves or chance_curve is None or any(c is None for c in curves):
        return "n/a"
    mean = np.mean([np.asarray(c[:N_MAX], float) for c in curves], 0)
    return "yes" if np.all(mean > np.asarray(chance_curve[:N_MAX], float)) else "no"


def _report(rows, chance, towns, seeds, base, cpu, sets=()) -> str:
    keys = ("R@1", "R@5", "R@10")
    lines = [
        f"# Learning spread: {len(seeds)} training seeds x {len(towns)} held-out towns",
        "",
        f"The demo's recipe ({base.steps} steps of {base.batch_text()}, {base.train_towns} training towns"
        + (f"; with {', '.join(sets)}" if sets else "")
        + f"), {cpu}.",
        "R@1 / R@5 / R@10 in %, at 10 m, without random yaw.",
        "",
        "| town | "
        + " | ".join(f"seed {s}" for s in seeds)
        + " | mean | range (R@1, R@5) | random ranking | target met | above chance to N=25 |",
        "|---|" + "---|" * (len(seeds) + 5),
    ]
    for name in towns:
        runs = [rows[s][name] for s in seeds]
        mean = {k: float(np.mean([r[k] for r in runs])) for k in keys}
        rng = {k: (min(r[k] for r in runs), max(r[k] for r in runs)) for k in ("R@1", "R@5")}
        met = all(mean[k] >= TARGETS[k] for k in keys)
        cells = [" / ".join(f"{100 * r[k]:.1f}" for k in keys) for r in runs]
        lines.append(
            f"| {name} | "
            + " | ".join(cells)
            + f" | {' / '.join(f'{100 * mean[k]:.1f}' for k in keys)}"
            + f" | {100 * rng['R@1'][0]:.1f}-{100 * rng['R@1'][1]:.1f}, {100 * rng['R@5'][0]:.1f}-{100 * rng['R@5'][1]:.1f}"
            + f" | {' / '.join(f'{100 * chance[name][k]:.1f}' for k in keys)}"
            + f" | {'yes' if met else 'no'} | {_above_chance([r.get('curve') for r in runs], chance[name].get('curve'))} |"
        )
    if "K" in towns:
        r5 = float(np.mean([rows[s]["K"]["R@5"] for s in seeds]))
        margin = r5 - chance["K"]["R@5"]
        met = "met" if margin >= TABLE3_R5_MARGIN else "not met"
        lines += [
            "",
            f"Table III on K (the KITTI-360-layout drive): mean R@5 {100 * margin:+.1f} points over the random "
            f"ranking; the target of +{100 * TABLE3_R5_MARGIN:.0f}: {met}.",
        ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
