"""The paper's Table III on synthetic data (`xmodal-demo --kitti360`): train on KITTI-layout towns,
test on a KITTI-360-layout drive, at full length and on its first third.

    synthesise the training towns (KITTI layout) -> prepare -> train (the main demo's stages)
      -> synthesise a held-out drive in the KITTI-360 layout (its own rig: 1408x376 images, the
         camera 0.8 m ahead of the level Velodyne and looking 4.8° down, a stop without poses)
      -> xmodal-prep kitti360
      -> evaluate trained and untrained weights, lengths full and third
      -> DEMO_OUT/report-kitti360.md

The training stages are the main demo's (`.stages`), with its names and settings, so in an OUT
where `xmodal-demo` already ran they are reused (and the other way round): the model of the
report is the main demo's model. What changes between train and test is the layout and the
sensor mounting, as between KITTI and KITTI-360; the town (seed) and the route differ too, as in
the main demo.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Any

from .config import DemoConfig
from .report import plot_loss, verdict_shortfall
from .runner import _Stages
from .stages import DemoRun, Stage, prep_stage, prep_train, run_evaluation, synth_held_out, synth_train, train_model

__all__ = ["KITTI360_STAGES", "STOP_FRAMES", "TEST_DRIVE", "run_kitti360_demo", "write_kitti360_report"]

#: The drive number of the test drive (KITTI-360's first sequence of Table III).
TEST_DRIVE = "0000"
#: Frames the car stands at the drive's stop (no pose, as in KITTI-360).
STOP_FRAMES = 5


def _test_root(run: DemoRun) -> Path:
    return run.out / "towns" / "test-kitti360"


def _test_store(run: DemoRun) -> Path:
    return run.out / "stores" / "test-kitti360.zarr"


def synth_kitti360(run: DemoRun, step: str) -> None:
    """The held-out town as a KITTI-360-layout drive, with a stop without poses."""
    cfg = run.cfg
    synth_held_out(
        run,
        "synth_kitti360",
        f"{step} synthesise the held-out drive in the KITTI-360 layout ({cfg.test_frames} posed "
        f"frames, seed {cfg.test_seed}, a {STOP_FRAMES}-frame stop)",
        _test_root(run),
        TEST_DRIVE,
        # "mount": the rig rides a level car (its Velodyne level, camera 0 looking down), so a
        # drive synthesised with the camera level and the Velodyne tilted is made again.
        {
            "frames": cfg.test_frames,
            "seed": cfg.test_seed,
            "drive": TEST_DRIVE,
            "stop": STOP_FRAMES,
            "mount": "level_car",
        },
        layout="kitti360",
        stop_frames=STOP_FRAMES,
    )


def prep_kitti360(run: DemoRun, step: str) -> None:
    """The test store, as `xmodal-prep kitti360` makes it."""
    from ..readers.kitti360 import CROP_RULE

    prep_stage(
        run,
        "prep_kitti360",
        f"{step} prepare the test store (xmodal-prep kitti360)",
        (_test_root(run), [TEST_DRIVE], "synth_kitti360"),
        _test_store(run),
        layout="kitti360",
        # The crop rule is the reader's, not a setting: named here so that a store cut by an
        # older rule (full width) is prepared again rather than reused.
        stamp={"crop": CROP_RULE},
    )


def eval_kitti360(run: DemoRun, step: str) -> None:
    """Trained and untrained weights on the drive, its full length and its first third."""
    from ..eval.config import EvalConfig

    cfg, specs = run.cfg, run.model_specs()
    ecfg = EvalConfig(
        view_stride=cfg.view_stride,
        seed=cfg.seed,
        batch=cfg.eval_batch,
        threshold=cfg.threshold,
        lengths=("full", "third"),
    )
    run_evaluation(
        run,
        "eval_kitti360",
        f"{step} evaluate on the KITTI-360-layout drive, full length and first third",
        {"eval": ecfg.to_dict(), "specs": specs},
        ("prep_kitti360", "train"),
        run.out / "eval-kitti360",
        store=_test_store(run),
        seq=f"kitti360/{TEST_DRIVE}",
        specs=specs,
        config=ecfg,
    )


#: The KITTI-360 demo, in order: (step label, stage); the first three are the main demo's.
KITTI360_STAGES: tuple[tuple[str, Stage], ...] = (
    ("1/6", synth_train),
    ("2/6", functools.partial(prep_train, title="prepare the training store (KITTI layout)")),
    ("3/6", train_model),
    ("4/6", synth_kitti360),
    ("5/6", prep_kitti360),
    ("6/6", eval_kitti360),
)


def run_kitti360_demo(
    out: str | Path = "demo_out", config: DemoConfig | None = None, quick: bool = False, progress: bool = True
) -> dict[str, Any]:
    """Run the KITTI -> KITTI-360 generalisation demo into ``out``; returns the results (also
    ``out/eval-kitti360/results.json``) and writes ``out/report-kitti360.md``."""
    cfg = config or (DemoConfig.quick() if quick else DemoConfig())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    st = _Stages(out, progress)
    t_all = time.perf_counter()
    run = DemoRun(st, cfg, out, progress)
    for step, stage in KITTI360_STAGES:
        stage(run, step)
    plot_loss(run.run_dir / "log.csv", out / "loss.png")
    report = write_kitti360_report(out, cfg, run.results, time.perf_counter() - t_all)
    st.console.print(f"report: {report}")
    return run.results


def write_kitti360_report(out: Path, cfg: DemoConfig, results: dict, total_s: float) -> Path:
    """``out/report-kitti360.md``: the Table III rows (full, first third) of every model."""
    from ..eval.report import markdown_table

    lengths = results.get("lengths", {})
    lines = [
        "# KITTI -> KITTI-360 (synthetic): the paper's Table III protocol",
        "",
        f"Trained on {cfg.train_towns} KITTI-layout town(s) ({cfg.towns_text()}, {cfg.train_frames} frames each, "
        f"KITTI-00's rig: 1241x376 camera 2, the HDL-64E at Tr); tested on a held-out KITTI-360-layout drive "
        f"(drive {TEST_DRIVE}, seed {cfg.test_seed}, {cfg.test_frames} posed frames and a {STOP_FRAMES}-frame stop "
        f"without poses; 1408x376 rectified camera 0, its network image cut to KITTI camera 2's 81.6° of its 104°, "
        f"in the band that looks as high above the Velodyne's level as KITTI's, as for real KITTI-360; the Velodyne "
        f"mounted as KITTI-360's).",
        "",
        "Rows: the whole drive, and its first third in recording order (`@third`: store rows 0 .. ceil(N/3) - 1, "
        "queries and database alike; the paper does not say which third).",
        "",
    ]
    for key, info in lengths.items():
        lines.append(f"- `{key}`: {info['frames']} frames (frame ids {info['frame_ids'][0]}..{info['frame_ids'][1]})")
    lines += ["", markdown_table(results), ""]
    lines += [table3_verdict(results, seq) for seq in results["sequences"]]
    lines += ["", f"Total {total_s:.0f} s (stages reused from an earlier run count 0)."]
    path = out / "report-kitti360.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def table3_verdict(results: dict, seq: str) -> str:
    """One line on ``seq`` (a drive or its ``@third``): does the KITTI-trained model carry over?

    The main demo's rule (`report.verdict_shortfall`): at least 5 points of R@1 and of R@5 over the better
    of the untrained weights and the random ranking; the margins over the random ranking are
    given either way."""
    by, chance = results["sequences"][seq], results["chance"][seq]
    trained, untrained = (by[k]["standard"] for k in list(by)[:2])

    def known(k: str) -> bool:  # R@N is None where the database holds fewer than N clouds
        return all(d.get(k) is not None for d in (trained, untrained, chance))

    margins = ", ".join(
        f"{100 * (trained[k] - chance[k]):+.1f} points of {k}" for k in ("R@1", "R@5", "R@10") if known(k)
    )
    if not (known("R@1") and known("R@5")):
        return f"- **`{seq}`: too few clouds to judge** (R@5 needs 5 or more): {margins or 'no margin'}."
    short = verdict_shortfall(trained, untrained, chance)
    if short:
        head = f"**`{seq}`: the KITTI-trained model does NOT clearly carry over** (short at {', '.join(short)})"
    else:
        head = f"**`{seq}`: the KITTI-trained model carries over**"
    return (
        f"- {head}: {margins} over the random ranking; the rule asks 5 points of R@1 and of R@5 over the "
        "better of the untrained weights and the random ranking."
    )
