"""The paper's Table III on synthetic data (`xmodal-demo --kitti360`): train on KITTI-layout towns,
test on a KITTI-360-layout drive, at full length and on its first third.

    synthesise the training towns (KITTI layout) -> prepare -> train (the main demo's stages)
      -> synthesise a held-out drive in the KITTI-360 layout (its own rig: 1408x376 images, the
         Velodyne pitched and mounted elsewhere, a stop without poses) -> xmodal-prep kitti360
      -> evaluate trained and untrained weights, lengths full and third
      -> DEMO_OUT/report-kitti360.md

The training stages have the main demo's names and settings, so in an OUT where `xmodal-demo`
already ran they are reused (and the other way round): the model of the report is the main
demo's model. What changes between train and test is the layout and the sensor mounting, as
between KITTI and KITTI-360; the town (seed) and the route differ too, as in the main demo.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from .demo import (
    DemoConfig,
    _plot_loss,
    _Stages,
    _write_poses,
    held_out_route,
    stage_prep_train,
    stage_synth_train,
    stage_train,
)

#: The drive number of the test drive (KITTI-360's first sequence of Table III).
TEST_DRIVE = "0000"
#: Frames the car stands at the drive's stop (no pose, as in KITTI-360).
STOP_FRAMES = 5


def run_kitti360_demo(
    out: str | Path = "demo_out", config: DemoConfig | None = None, quick: bool = False, progress: bool = True
) -> dict[str, Any]:
    """Run the KITTI -> KITTI-360 generalisation demo into ``out``; returns the results (also
    ``out/eval-kitti360/results.json``) and writes ``out/report-kitti360.md``."""
    from .config import PrepConfig
    from .eval import evaluate
    from .eval.config import EvalConfig
    from .prep import PrepOptions, prepare
    from .readers.kitti360 import CROP_RULE
    from .synth import generate

    cfg = config or (DemoConfig.quick() if quick else DemoConfig())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    st = _Stages(out, progress)
    t_all = time.perf_counter()
    train_root, test_root = out / "towns" / "train", out / "towns" / "test-kitti360"
    train_store, test_store = out / "stores" / "train.zarr", out / "stores" / "test-kitti360.zarr"
    run_dir, eval_dir = out / "run", out / "eval-kitti360"
    route_file = out / "routes" / "held_out_route.txt"

    # The same stage names, settings and dependencies as `run_demo`: an OUT shares them.
    stage_synth_train(st, cfg, train_root, progress, "1/6")
    stage_prep_train(st, cfg, train_root, train_store, progress, "2/6 prepare the training store (KITTI layout)")
    stage_train(st, cfg, train_store, run_dir, progress, "3/6")
    prep_cfg = PrepConfig()

    def synth_test():
        _write_poses(route_file, held_out_route(cfg.test_frames))
        generate(
            test_root,
            seq=TEST_DRIVE,
            frames=cfg.test_frames,
            seed=cfg.test_seed,
            trajectory=route_file,
            progress=progress,
            overwrite=True,
            workers=cfg.workers,
            layout="kitti360",
            stop_frames=STOP_FRAMES,
        )

    st.run(
        "synth_kitti360",
        f"4/6 synthesise the held-out drive in the KITTI-360 layout ({cfg.test_frames} posed "
        f"frames, seed {cfg.test_seed}, a {STOP_FRAMES}-frame stop)",
        {"frames": cfg.test_frames, "seed": cfg.test_seed, "drive": TEST_DRIVE, "stop": STOP_FRAMES},
        synth_test,
        test_root,
    )
    st.run(
        "prep_kitti360",
        "5/6 prepare the test store (xmodal-prep kitti360)",
        # The crop rule is the reader's, not a setting: named here so that a store cut by an
        # older rule (full width) is prepared again rather than reused.
        {"config": prep_cfg.to_dict(), "workers": cfg.workers, "crop": CROP_RULE},
        lambda: prepare(
            test_root,
            [TEST_DRIVE],
            test_store,
            config=prep_cfg,
            options=PrepOptions(workers=cfg.workers, progress=progress, layout="kitti360"),
        ),
        test_store,
        deps=("synth_kitti360",),
    )
    specs = [f"trained-{cfg.preset}={run_dir / 'last.pt'}", f"untrained:{cfg.preset}"]
    ecfg = EvalConfig(
        view_stride=cfg.view_stride,
        seed=cfg.seed,
        batch=cfg.eval_batch,
        threshold=cfg.threshold,
        lengths=("full", "third"),
    )
    results: dict[str, Any] = {}

    def do_eval():
        results.update(evaluate(test_store, f"kitti360/{TEST_DRIVE}", specs, eval_dir, ecfg, progress=progress))

    st.run(
        "eval_kitti360",
        "6/6 evaluate on the KITTI-360-layout drive, full length and first third",
        {"eval": ecfg.to_dict(), "specs": specs},
        do_eval,
        eval_dir,
        deps=("prep_kitti360", "train"),
    )
    if not results:
        results.update(json.loads((eval_dir / "results.json").read_text()))
    _plot_loss(run_dir / "log.csv", out / "loss.png")
    report = write_kitti360_report(out, cfg, results, time.perf_counter() - t_all)
    st.console.print(f"report: {report}")
    return results


def write_kitti360_report(out: Path, cfg: DemoConfig, results: dict, total_s: float) -> Path:
    """``out/report-kitti360.md``: the Table III rows (full, first third) of every model."""
    from .eval.report import markdown_table

    lengths = results.get("lengths", {})
    lines = [
        "# KITTI -> KITTI-360 (synthetic): the paper's Table III protocol",
        "",
        f"Trained on {cfg.train_towns} KITTI-layout town(s) ({cfg.towns_text()}, {cfg.train_frames} frames each, "
        f"KITTI-00's rig: 1241x376 camera 2, the HDL-64E at Tr); tested on a held-out KITTI-360-layout drive "
        f"(drive {TEST_DRIVE}, seed {cfg.test_seed}, {cfg.test_frames} posed frames and a {STOP_FRAMES}-frame stop "
        f"without poses; 1408x376 rectified camera 0, its network image cut to KITTI camera 2's 81.6° of its 104° "
        f"as for real KITTI-360, the Velodyne mounted as KITTI-360's).",
        "",
        "Rows: the whole drive, and its first third in recording order (`@third`: store rows 0 .. ceil(N/3) - 1, "
        "queries and database alike; the paper does not say which third).",
        "",
    ]
    for key, info in lengths.items():
        lines.append(f"- `{key}`: {info['frames']} frames (frame ids {info['frame_ids'][0]}..{info['frame_ids'][1]})")
    lines += ["", markdown_table(results), "", f"Total {total_s:.0f} s (stages reused from an earlier run count 0)."]
    path = out / "report-kitti360.md"
    path.write_text("\n".join(lines) + "\n")
    return path


__all__ = ["run_kitti360_demo", "write_kitti360_report", "TEST_DRIVE"]
