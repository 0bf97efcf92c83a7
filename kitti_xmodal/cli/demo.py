"""The whole pipeline on synthetic towns -> DEMO_OUT/report.md."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import typer

from kitti_xmodal.cli._app import check_out_path, command, run

app = typer.Typer(add_completion=False, help=__doc__)


@app.command()
@command("demo", kept="finished stages are kept in {out}; the same command reuses them")
def demo_cmd(
    out: Path = typer.Option(
        Path("demo_out"),
        "--out",
        help="output folder (report.md, eval/, run/, stores/, towns/); "
        "finished stages with unchanged settings are reused",
    ),
    quick: bool = typer.Option(
        False, "--quick", help="a smoke run at toy sizes (about a minute; the numbers mean nothing)"
    ),
    train_towns: int | None = typer.Option(None, "--train-towns", help="number of training towns (one seed each)"),
    train_frames: int | None = typer.Option(None, "--train-frames", help="frames of each training town"),
    train_route: str | None = typer.Option(
        None,
        "--train-route",
        help="training towns' route: 'drive' (one-way drives with turns) or 'default' (out and back)",
    ),
    train_attitude: float | None = typer.Option(
        None,
        "--train-attitude",
        help="degrees of road grade and body roll on the training routes, as on real drives (0 = level)",
    ),
    train_attitude_share: float | None = typer.Option(
        None,
        "--train-attitude-share",
        help="share of the training towns that get --train-attitude (spread evenly; the others stay level)",
    ),
    test_frames: int | None = typer.Option(None, "--test-frames", help="frames of the held-out test town"),
    steps: int | None = typer.Option(None, "--steps", help="training steps"),
    batch_size: int | None = typer.Option(None, "--batch-size", help="training items a step in each training process"),
    train_processes: int | None = typer.Option(
        None,
        "--train-processes",
        help="training processes of one torch thread each, averaging their gradients (1: one process on all threads)",
    ),
    peer_negatives: bool | None = typer.Option(
        None,
        "--peer-negatives/--no-peer-negatives",
        help="with several training processes, the other processes' items of each step as further "
        "negatives (of the view term; of the single-view baseline's InfoNCE); on by default, one process has none",
    ),
    lr: float | None = typer.Option(None, "--lr", help="learning rate"),
    workers: int | None = typer.Option(None, "--workers", help="xmodal-prep worker processes"),
    seed: int | None = typer.Option(None, "--seed", help="training, evaluation and random-yaw seed"),
    ablations: str = typer.Option(
        "",
        "--ablations",
        help="comma-separated baselines to train and evaluate too: "
        "single-360, no-geoc, cnn, liploc (each one more training run)",
    ),
    compare: bool = typer.Option(
        False,
        "--compare",
        help="also train the single-view LIP-Loc-style baseline on the "
        "same store (same steps and seed) and report both with and without random yaw "
        "(the paper's Table II)",
    ),
    fresh: bool = typer.Option(False, "--fresh", help="delete OUT first instead of reusing finished stages"),
    kitti360: bool = typer.Option(
        False,
        "--kitti360",
        help="the paper's Table III instead: test the model trained on "
        "KITTI-layout towns on a KITTI-360-layout drive, full length and first third "
        "(OUT/report-kitti360.md; shares the training stages with the main demo)",
    ),
    quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
) -> None:
    """Synthesise training towns and a held-out town, prepare, train the tiny preset, evaluate, write the report."""
    from kitti_xmodal.demo import DemoConfig, run_demo

    cfg = DemoConfig.quick() if quick else DemoConfig()
    given = {
        "train_towns": train_towns,
        "train_frames": train_frames,
        "train_route": train_route,
        "train_attitude": train_attitude,
        "train_attitude_share": train_attitude_share,
        "test_frames": test_frames,
        "steps": steps,
        "batch_size": batch_size,
        "train_processes": train_processes,
        "peer_negatives": peer_negatives,
        "lr": lr,
        "workers": workers,
        "seed": seed,
    }
    check_out_path(out)
    cfg = dataclasses.replace(
        cfg,
        **{k: v for k, v in given.items() if v is not None},
        ablations=tuple(a.strip() for a in ablations.split(",") if a.strip()),
        compare=compare,
    )
    if kitti360:
        import shutil

        from kitti_xmodal.demo.kitti360 import run_kitti360_demo

        if fresh and out.exists():
            shutil.rmtree(out)
        run_kitti360_demo(out, cfg, progress=not quiet)
        typer.echo(f"wrote {out / 'report-kitti360.md'}")
        return
    run_demo(out, cfg, fresh=fresh, progress=not quiet)
    typer.echo(f"wrote {out / 'report.md'}")


def main(argv: list[str] | None = None) -> None:
    run(app, "demo", argv)


if __name__ == "__main__":
    main()
