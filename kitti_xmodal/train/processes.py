"""Training in several processes of one machine, started from Python instead of ``torchrun``.

On a small CPU, PyTorch's threads help the demo's small tensors little: a `tiny` step of batch 4
on two threads took 0.89 times as long as on one (2-core AMD EPYC, docs/experiments.md, E22).
Two one-thread processes under DDP, each with its own batch, saw 1.5 times the items a second.
`train_processes` starts such processes with the same `train` as ``torchrun`` would run (each
rank takes its stride of the epoch's permutation, DDP averages the gradients, rank 0 writes the
run directory), so the run is the one ``torchrun --nproc_per_node K xmodal-train ...`` gives.

A failure in any process stops the others, and the first error is raised again here as itself
(a `StoreError` stays a `StoreError`), so the command line reports it as it would for one process.
"""

from __future__ import annotations

import os
import socket
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch

from .config import TrainConfig
from .loop import train


def train_processes(
    store,
    out_dir: str | Path,
    model_cfg,
    train_cfg: TrainConfig,
    processes: int = 2,
    threads: int | None = None,
    resume: bool = False,
    progress: bool = True,
    seqs: Sequence[str] | None = None,
) -> Path:
    """`train` in ``processes`` spawned processes of ``threads`` torch threads each (gloo on CPU,
    one GPU each on CUDA); returns the path of ``last.pt``. ``train_cfg.batch_size`` is each
    process's batch, so a step averages the gradients of ``processes x batch_size`` items.
    With ``processes=1`` it trains here, on ``threads`` threads. ``threads`` defaults to one a
    process, or to torch's current count when training here."""
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise ValueError(f"processes must be a whole number of at least 1, got {processes!r}")
    if threads is None:
        threads = 1 if processes > 1 else torch.get_num_threads()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a whole number of at least 1, got {threads!r}")
    if processes == 1:
        torch.set_num_threads(threads)
        return train(store, out_dir, model_cfg, train_cfg, resume=resume, progress=progress, seqs=seqs)
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    errors = ctx.SimpleQueue()
    args = (processes, _free_port(), threads, errors, store, out_dir, model_cfg, train_cfg, resume, progress, seqs)
    # The processes inherit the environment at their start, before torch's C++ logging is set up.
    # DDP keeps find_unused_parameters on (ablations switch whole branches off), and its reducer
    # then says once per process, at warning level, that the full model left nothing unused; a
    # level the user set is kept.
    saved = os.environ.get(_CPP_LOG)
    os.environ.setdefault(_CPP_LOG, "ERROR")
    try:
        mp.start_processes(_rank_main, args=args, nprocs=processes, join=True, start_method="spawn")
    except (mp.ProcessRaisedException, mp.ProcessExitedException) as failure:
        if not errors.empty():
            raise errors.get() from None  # the rank's own exception, not the launcher's summary
        raise RuntimeError(f"a training process failed: {failure}") from None
    finally:
        if saved is None:
            os.environ.pop(_CPP_LOG, None)
    return Path(out_dir) / "last.pt"


_CPP_LOG = "TORCH_CPP_LOG_LEVEL"


def _free_port() -> int:
    """A TCP port free now on the loopback interface, for the process group's rendezvous."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rank_main(rank, world, port, threads, errors, store, out_dir, model_cfg, train_cfg, resume, progress, seqs):
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world)
    )
    torch.set_num_threads(threads)
    # DDP's reducer warns once that a depthwise kernel's gradient is laid out unlike its bucket;
    # it copies that one gradient, which the measured step times include
    warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
    try:
        train(store, out_dir, model_cfg, train_cfg, resume=resume, progress=progress and rank == 0, seqs=seqs)
    except BaseException as e:
        try:
            errors.put(e)
        except Exception:  # an exception that cannot be pickled: the launcher reports the exit instead
            pass
        raise


__all__ = ["train_processes"]
