"""The training loop behind `xmodal-train`, its run directory and its checkpoints.

Run directory (RUN_DIR):
- ``config.json``: the resolved model and training configs, the store's fingerprint, the
  world size and device, written before the first step;
- ``log.csv``: one row per logged step with every loss term (averaged over ranks), the learning
  rate, the epoch and the wall time;
- ``last.pt``: the checkpoint (`kitti_xmodal.train.checkpoint`), rewritten atomically every
  ``ckpt_every`` steps and at the end.

The checkpoint's format, and reading it back (`load_checkpoint`), are in
`kitti_xmodal.train.checkpoint`; the stores a run reads, and their fingerprint, in
`kitti_xmodal.train.stores`.

Resume: the data order depends only on (seed, epoch, index) and the sampler skips the batches an
epoch has already run, so a resumed run sees the same batches as an uninterrupted one, and the
optimiser, scheduler and RNG states continue from the checkpoint.

Multi-process: run under ``torchrun --nproc_per_node K``; each rank takes its stride of the
epoch's permutation, DDP averages the gradients (gloo on CPU, NCCL on GPU), rank 0 writes.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import random
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader

from .. import __version__
from ..errors import CheckpointError, StoreError
from ..progress import Bars
from .checkpoint import (
    CKPT_FORMAT,
    CKPT_VERSION,
    RESUME_FREE,
    comparable,
    load_checkpoint,
    read_checkpoint,
    rng_state,
    set_rng_state,
    weights_mismatch,
    write_checkpoint,
)
from .config import TrainConfig
from .schedule import build_scheduler
from .stores import TrainingData, fit_model_to_store, store_paths, training_data

# `load_checkpoint` and `CheckpointError` were first documented here (docs/CONTRACTS.md).
__all__ = ["train", "load_checkpoint", "CheckpointError", "pick_device", "worker_start_method", "METHODS"]

CKPT_NAME = "last.pt"
CONFIG_NAME = "config.json"
LOG_NAME = "log.csv"


# ---------------------------------------------------------------------------- the step module
class _TrainStep(nn.Module):
    """Runs both encoders in one `forward`, so DDP sees (and synchronises) every parameter."""

    def __init__(self, model: nn.Module, view_width: int, view_stride: int, with_far: bool = True):
        super().__init__()
        self.model = model
        self.view_width, self.view_stride = view_width, view_stride
        self.with_far = with_far
        # Staged training's second phase (train.freeze_range_at): the range branch runs without
        # gradients. Its outputs are not cached: yaw rolls, mirrors and splices give every step
        # clouds it has not seen in that form, and a roll by a view stride is not a whole number
        # of the pyramid's column strides, so no stored descriptor would be exact.
        self.range_frozen = False

    def _encode_range(self, clouds):
        with torch.no_grad() if self.range_frozen else nullcontext():
            return self.model.encode_range(clouds, self.view_width, self.view_stride)

    def forward(self, image, range_pos, range_neg):
        out_img = self.model.encode_image(image)
        if not self.with_far:  # the scene term is off: t3 would be encoded for nothing
            return out_img, self._encode_range(range_pos), None
        # One encoder call for both clouds halves the per-call overhead and keeps batch
        # statistics (if the backbone has any) shared between positive and negative clouds.
        B = range_pos.shape[0]
        out_r = self._encode_range(torch.cat([range_pos, range_neg]))
        out_pos = {k: v[:B] for k, v in out_r.items()}
        out_neg = {k: v[B:] for k, v in out_r.items()}
        return out_img, out_pos, out_neg


# ---------------------------------------------------------------------------- methods
@dataclasses.dataclass(frozen=True)
class _Method:
    """How one method (`ModelConfig.method`) trains on the store's batches (docs/CONTRACTS.md, "Training batch")."""

    fit: Callable  # (model_cfg, dataset, train_cfg) -> model_cfg with what it needs from the store; raises ValueError
    step_module: Callable  # (model, dataset, model_cfg) -> nn.Module running every encoder the loss needs
    forward: Callable  # (step_module, batch) -> outputs
    # (outputs, batch, model_cfg, train_cfg, others) -> dict of loss terms with "total"; others:
    # what the step has beyond its own batch (the cloud memory, the other processes' items) or None
    loss: Callable


def _xmodal_loss(out, batch, model_cfg, train_cfg, memory=None):
    from .losses import joint_loss

    # The circle loss works on exponentials of scaled similarities: keep it in float32.
    out_img, out_pos, out_neg = ({k: v.float() for k, v in o.items()} if o is not None else None for o in out)
    return joint_loss(out_img, out_pos, out_neg, batch, model_cfg, memory)


def _xmodal_fit(model_cfg, dataset, train_cfg: TrainConfig):
    # Refuse views the head cannot place (model.head_grid=stem needs whole stem columns) before the first step.
    model_cfg.view_geometry(dataset.view_width, dataset.view_stride)
    if model_cfg.loss_scene and not train_cfg.require_far:
        raise ValueError(
            "train.require_far=false keeps images without a far cloud t3, which the scene term needs: "
            "set model.loss_scene=false too, or keep train.require_far=true"
        )
    return model_cfg


def _liploc_fit(model_cfg, dataset, train_cfg: TrainConfig):
    from ..data.adapters import camera_columns, check_same_camera

    if train_cfg.freeze_range_at:
        raise ValueError(
            "train.freeze_range_at is staged training of the multi-view model (model.method=xmodal); "
            "model.method=liploc trains both encoders throughout: set train.freeze_range_at=0"
        )

    if train_cfg.yaw_roll:
        raise ValueError(
            "model.method=liploc encodes the cloud's forward camera columns, which a yaw roll moves "
            "away from the image's view: set train.yaw_roll=false"
        )
    if train_cfg.splice:
        raise ValueError(
            "model.method=liploc labels a pair by its frames' positions, which a spliced item of several "
            "frames does not have: set train.splice=0"
        )
    # One store, or each store of a MultiStoreDataset: every sequence must crop the same columns.
    from ..data.multi import MultiStoreDataset

    parts = dataset.parts if isinstance(dataset, MultiStoreDataset) else [dataset]
    spans = []
    for part in parts:
        st = part.store  # the store the dataset was built from, opened once
        spans += [
            camera_columns(st[s].K_net, st[s].T_L_C2, part.stored_image_size[1], part.stored_range_size[1])
            for s in part.seqs
        ]
    where = ", ".join(str(p.path) for p in parts)
    return dataclasses.replace(model_cfg, camera_columns=check_same_camera(spans, where))


def _liploc_step(model, dataset, model_cfg):
    from ..model.liploc import LipLocStep

    return LipLocStep(model)


def _liploc_loss(out, batch, model_cfg, train_cfg, everyone=None):
    from ..model.liploc import liploc_loss

    return liploc_loss(out, batch, model_cfg, train_cfg.positive_distance, train_cfg.far_distance, everyone)


METHODS: dict[str, _Method] = {
    "xmodal": _Method(
        fit=_xmodal_fit,
        step_module=lambda model, dataset, cfg: _TrainStep(
            model, dataset.view_width, dataset.view_stride, with_far=cfg.loss_scene
        ),
        forward=lambda step, batch: step(batch["image"], batch["range_pos"], batch["range_neg"]),
        loss=_xmodal_loss,
    ),
    "liploc": _Method(
        fit=_liploc_fit,
        step_module=_liploc_step,
        forward=lambda step, batch: step(batch["image"], batch["range_pos"]),
        loss=_liploc_loss,
    ),
}


# ---------------------------------------------------------------------------- helpers
def _dist_env() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    return world, rank, local


def pick_device(spec: str, local_rank: int = 0) -> torch.device:
    """'auto' takes the GPU when there is one, else the CPU."""
    if spec == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    dev = torch.device(spec)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {spec!r} asked for, but no CUDA GPU is available")
    return dev


def worker_start_method() -> str | None:
    """How DataLoader workers start: fork, unless a Numba parallel kernel already ran here.

    A forked child inherits the parent's OpenMP/TBB thread pool in a broken state and dies on
    its first parallel call (shared/architecture.md); the workqueue layer survives fork. Spawned
    workers cost an interpreter start each, so they are used only when needed.
    """
    numba = sys.modules.get("numba")
    if numba is None:
        return None
    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel has run in this process
        return None
    return None if layer == "workqueue" else "spawn"


# ---------------------------------------------------------------------------- the loop
def train(
    store: str | Path,
    out_dir: str | Path,
    model_cfg,
    train_cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    seqs: Sequence[str] | None = None,
) -> Path:
    """Train `model_cfg` (a ModelConfig or a preset name) on the store's sequences (default all)
    and return the path of ``last.pt``.

    Under ``torchrun`` (WORLD_SIZE > 1) it joins the process group and trains with DDP.
    Raises StoreError for an unusable store, CheckpointError for a bad resume, ValueError for
    an existing run directory without ``resume``.
    """
    paths, out_dir = store_paths(store), Path(out_dir)
    if isinstance(model_cfg, str):
        from ..model import ModelConfig

        model_cfg = ModelConfig.preset(model_cfg)
    world, rank, local = _dist_env()
    distributed = world > 1
    device = pick_device(train_cfg.device, local)
    owns_group = False
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        owns_group = True
    if device.type == "cuda":
        torch.cuda.set_device(device)
    try:
        return _train(paths, out_dir, model_cfg, train_cfg, resume, progress, seqs, device, world, rank)
    finally:
        if owns_group:
            dist.destroy_process_group()


@dataclasses.dataclass
class _Run:
    """What one training run holds between its steps: the model, its optimiser and where it stands."""

    model_cfg: Any
    train_cfg: TrainConfig
    model: nn.Module
    step_mod: nn.Module  # the model's both encoders, DDP-wrapped when distributed
    opt: torch.optim.Optimizer
    sched: Any
    scaler: Any  # GradScaler for float16 autocast, else None
    ema: Any  # AveragedModel when ema_decay > 0, else None
    use_amp: bool
    amp_dtype: torch.dtype
    device: torch.device
    distributed: bool
    is_main: bool
    resolved: dict[str, Any]  # what config.json holds
    sched_per_step: bool = False  # the schedule steps every step (cosine), else every epoch (StepLR)
    memory: Any = None  # CloudMemory when train.memory_size > 0 (the main model only)
    peers: Any = None  # PeerClouds (PeerBatch for liploc) when train.peer_negatives (under DDP)
    step: int = 0


def _train(paths, out_dir, model_cfg, train_cfg, resume, progress, seqs, device, world, rank) -> Path:
    ckpt_path = _check_run_dir(out_dir, resume)
    _seed_everything(train_cfg)
    method = METHODS[model_cfg.method]
    data = training_data(paths, model_cfg, train_cfg.data, seqs)
    dataset = data.dataset
    model_cfg = method.fit(fit_model_to_store(model_cfg, dataset), dataset, train_cfg)
    sampler, bpe, total = _plan(paths, dataset, train_cfg, world, rank)
    resolved = _resolved_config(data, model_cfg, train_cfg, bpe, total, world, device)
    run = _build_run(model_cfg, train_cfg, dataset, device, world > 1, rank == 0, resolved, total)
    if resume:
        _resume(run, ckpt_path, out_dir)
    _write_config(run, out_dir)
    loader = _make_loader(dataset, sampler, train_cfg, device)
    _run_steps(run, loader, sampler, dataset, bpe, total, ckpt_path, out_dir, progress)
    return ckpt_path


def _check_run_dir(out_dir: Path, resume: bool) -> Path:
    ckpt_path = out_dir / CKPT_NAME
    if not resume and ckpt_path.exists():
        raise ValueError(
            f"{out_dir} already holds a run ({CKPT_NAME}); pass --resume to continue it or choose another --out"
        )
    if resume and not ckpt_path.exists():
        raise CheckpointError(f"{ckpt_path}: nothing to resume (no checkpoint in {out_dir})")
    return ckpt_path


def _seed_everything(train_cfg: TrainConfig) -> None:
    torch.manual_seed(train_cfg.seed)
    np.random.seed(train_cfg.seed)
    random.seed(train_cfg.seed)
    if train_cfg.deterministic:
        torch.use_deterministic_algorithms(True)


def _plan(store: Path | list[Path], dataset, train_cfg: TrainConfig, world: int, rank: int):
    """(sampler, batches per epoch, total steps) of the run."""
    from ..data import EpochSampler

    sampler = EpochSampler(len(dataset), seed=train_cfg.seed, shuffle=train_cfg.shuffle, num_replicas=world, rank=rank)
    bpe = sampler.per_rank // train_cfg.batch_size
    if bpe == 0:
        raise StoreError(
            f"{store}: {len(dataset)} training items give {sampler.per_rank} per rank, fewer than batch_size "
            f"{train_cfg.batch_size}; lower batch_size or use more data"
        )
    total = train_cfg.steps if train_cfg.steps > 0 else train_cfg.epochs * bpe
    return sampler, bpe, total


def _resolved_config(
    data: TrainingData, model_cfg, train_cfg: TrainConfig, bpe: int, total: int, world: int, device: torch.device
) -> dict[str, Any]:
    """What config.json holds: the settings, the store's fingerprint, and what they made of the data."""
    dataset = data.dataset
    return {
        "model": model_cfg.to_dict(),
        "train": train_cfg.to_dict(),
        "store": data.fingerprint,
        "data": {
            "items": len(dataset),
            "batches_per_epoch": bpe,
            "total_steps": total,
            "image_size": list(dataset.image_size),
            "range_size": list(dataset.range_size),
            "model_view_width": dataset.model_view_width,
            "model_view_stride": dataset.model_view_stride,
            "num_views": dataset.num_views,
            "dropped_no_far": dataset.dropped_no_far,
        },
        "world_size": world,
        "device": str(device),
        "toolkit_version": __version__,
    }


def _build_run(
    model_cfg,
    train_cfg: TrainConfig,
    dataset,
    device: torch.device,
    distributed: bool,
    is_main: bool,
    resolved: dict[str, Any],
    total_steps: int,
) -> _Run:
    """The model (fresh weights from the seeded RNG), its step module, optimiser, scheduler, scaler and average."""
    from ..model import build_model

    model = build_model(model_cfg).to(device)
    # encode_range takes (L, Δ) in store columns and scales them to the preset itself.
    step_mod = METHODS[model_cfg.method].step_module(model, dataset, model_cfg)
    if train_cfg.compile:
        step_mod.compile()  # in place: parameter names, and so checkpoints, stay those of the eager model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        # Ablations switch whole branches off; unused parameters must not stall the all-reduce.
        step_mod = DDP(
            step_mod, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
        )
    # The fused kernel updates all 270 tensors of `tiny` in one call: 1.7 ms a step instead of 8.7 on 2 CPU cores.
    opt = torch.optim.AdamW(
        model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay, fused=device.type in ("cpu", "cuda")
    )
    sched, per_step = build_scheduler(opt, train_cfg, total_steps)
    # bfloat16 keeps float32's exponent range: no GradScaler (the checkpoint's "scaler" stays None).
    use_amp, amp_dtype, scaler = train_cfg.amp == "bf16", torch.bfloat16, None
    if use_amp and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ValueError(
            f"train.amp=bf16: {torch.cuda.get_device_name(device)} has no bfloat16 support; use train.amp=off"
        )
    ema = None
    if train_cfg.ema_decay > 0:
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(train_cfg.ema_decay), use_buffers=True)
    return _Run(
        model_cfg,
        train_cfg,
        model,
        step_mod,
        opt,
        sched,
        scaler,
        ema,
        use_amp,
        amp_dtype,
        device,
        distributed,
        is_main,
        resolved,
        sched_per_step=per_step,
        memory=_build_memory(model_cfg, train_cfg, dataset),
        peers=_build_peers(model_cfg, train_cfg, dataset, distributed),
    )


def _build_peers(model_cfg, train_cfg: TrainConfig, dataset, distributed: bool):
    """The other processes' items of each step (train.peer_negatives), or None: their clouds for
    the multi-view model's view term, their whole batch for the single-view baseline's InfoNCE."""
    if not train_cfg.peer_negatives:
        return None
    if not distributed:
        raise ValueError("train.peer_negatives needs several training processes (torchrun or train_processes)")
    from .peers import PeerBatch, PeerClouds

    # A group of its own (every rank creates it, in the same order): DDP's all-reduces run on
    # the default group from another thread, and two collectives on one group must not interleave.
    group = dist.new_group(backend=dist.get_backend())
    if model_cfg.method == "liploc":
        return PeerBatch(group)
    return PeerClouds(
        dataset, train_cfg.far_distance, model_cfg.view_thresholds, model_cfg.loss_distinct_sequences, group
    )


def _build_memory(model_cfg, train_cfg: TrainConfig, dataset):
    """The cloud memory of the view term, or None (off, or a method without view descriptors)."""
    if train_cfg.memory_size <= 0:
        return None
    if model_cfg.method != "xmodal":
        raise ValueError(f"train.memory_size is for model.method=xmodal, not {model_cfg.method!r}")
    from .memory import CloudMemory

    return CloudMemory(
        train_cfg.memory_size,
        train_cfg.memory_k,
        dataset,
        train_cfg.far_distance,
        model_cfg.view_thresholds,
        model_cfg.loss_distinct_sequences,
    )


def _resume(run: _Run, ckpt_path: Path, out_dir: Path) -> None:
    """Load the checkpoint's weights, optimiser, scheduler, scaler, average and RNG states into ``run``,
    after checking that the run's settings are those it was started with."""
    ck = read_checkpoint(ckpt_path, "cpu")
    old_cfg_path = out_dir / CONFIG_NAME
    if old_cfg_path.exists():
        old = json.loads(old_cfg_path.read_text())
        if comparable(old) != comparable(json.loads(json.dumps(run.resolved, default=str))):
            raise CheckpointError(
                f"{out_dir}: the run was started with other model, training or store settings or world size "
                f"(see {old_cfg_path}); only {sorted(RESUME_FREE)} may change on --resume"
            )
    old_name = (ck.get("model_config") or {}).get("name")
    if old_name is not None and old_name != run.model_cfg.name:
        raise CheckpointError(
            f"{ckpt_path}: was trained with preset {old_name!r}, not {run.model_cfg.name!r}; "
            f"resume with --preset {old_name} or choose another --out"
        )
    problem = weights_mismatch(run.model, ck["model"], run.model_cfg)
    if problem:
        raise CheckpointError(f"{ckpt_path}: {problem}")
    try:
        run.model.load_state_dict(ck["model"])
        run.opt.load_state_dict(ck["optimizer"])
        run.sched.load_state_dict(ck["scheduler"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{ckpt_path}: does not fit this run's model or optimiser ({exc})") from None
    if run.scaler is not None and ck.get("scaler"):
        run.scaler.load_state_dict(ck["scaler"])
    if run.memory is not None:
        if ck.get("memory") is None:
            raise CheckpointError(f"{ckpt_path}: holds no cloud memory to resume")
        run.memory.load_state_dict(ck["memory"])
    if run.ema is not None:
        if ck.get("model_ema") is None:
            raise CheckpointError(f"{ckpt_path}: holds no moving average of the weights to resume")
        run.ema.module.load_state_dict(ck["model_ema"])
        run.ema.n_averaged.fill_(int(ck["step"]))
    set_rng_state(ck["rng"])
    run.step = int(ck["step"])


def _write_config(run: _Run, out_dir: Path) -> None:
    if run.distributed:
        dist.barrier()  # every rank has compared against the old config.json before rank 0 rewrites it
    if run.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / CONFIG_NAME).write_text(json.dumps(run.resolved, indent=2, sort_keys=True, default=str))


def _make_loader(dataset, sampler, train_cfg: TrainConfig, device: torch.device) -> DataLoader:
    loader_kw: dict[str, Any] = {}
    if train_cfg.num_workers > 0:
        ctx = worker_start_method()
        loader_kw = {"num_workers": train_cfg.num_workers, "persistent_workers": False, "multiprocessing_context": ctx}
    # An own generator keeps DataLoader's per-iterator base seed from consuming the global torch
    # RNG, which would make a resumed run's dropout draws differ from an uninterrupted run's.
    return DataLoader(
        dataset,
        batch_size=train_cfg.batch_size,
        sampler=sampler,
        drop_last=True,
        pin_memory=device.type == "cuda",
        generator=torch.Generator().manual_seed(train_cfg.seed),
        **loader_kw,
    )


def _save(run: _Run, ckpt_path: Path, epoch_next: int) -> None:
    if not run.is_main:
        return
    write_checkpoint(
        {
            "format": CKPT_FORMAT,
            "version": CKPT_VERSION,
            "toolkit_version": __version__,
            "model_config": run.model_cfg.to_dict(),
            "model": run.model.state_dict(),
            "optimizer": run.opt.state_dict(),
            "scheduler": run.sched.state_dict(),
            "scaler": run.scaler.state_dict() if run.scaler is not None else None,
            "step": run.step,
            "epoch": epoch_next,
            "train_config": run.train_cfg.to_dict(),
            "store": run.resolved["store"],
            "rng": rng_state(),
            "model_ema": run.ema.module.state_dict() if run.ema is not None else None,
            "memory": run.memory.state_dict() if run.memory is not None else None,
        },
        ckpt_path,
    )


def _run_steps(
    run: _Run, loader, sampler, dataset, bpe: int, total: int, ckpt_path: Path, out_dir: Path, progress: bool
) -> None:
    """Steps from ``run.step`` to ``total``: log, show progress and checkpoint as the settings say."""
    cfg = run.train_cfg
    method = METHODS[run.model_cfg.method]
    logger = _CsvLog(out_dir / LOG_NAME, resume_from=run.step) if run.is_main else None
    t0 = time.perf_counter()
    run.step_mod.train()
    try:
        with Bars(progress and run.is_main, postfix=True) as bars:
            bar = bars.add("train", total, completed=run.step)
            while run.step < total:
                epoch, offset = divmod(run.step, bpe)
                sampler.set_epoch(epoch, skip=offset * cfg.batch_size)
                dataset.set_epoch(epoch)
                for batch in loader:
                    _set_stage(run)
                    lr = run.opt.param_groups[0]["lr"]
                    losses = _one_step(run, method, batch)
                    if run.ema is not None:
                        run.ema.update_parameters(run.model)
                    run.step += 1
                    step = run.step
                    if run.sched_per_step or step % bpe == 0:
                        run.sched.step()  # StepLR counts epochs, the cosine steps
                    terms = _reduce_terms(losses, run.distributed)
                    if logger and (step % cfg.log_every == 0 or step == total):
                        logger.write(step, epoch, lr, terms, time.perf_counter() - t0)
                    if bars.enabled:
                        bars.update(bar, step, _bar_text(terms, lr, epoch))
                    if step % cfg.ckpt_every == 0 or step == total:
                        _save(run, ckpt_path, step // bpe)
                    if step >= total:
                        break
        if run.distributed:
            _check_in_sync(run.model)
    finally:
        if logger:
            logger.close()
    if run.distributed:
        dist.barrier()


def _set_stage(run: _Run) -> None:
    """Staged training (train.freeze_range_at): from that step on, the range branch is frozen.

    It follows the step count alone, so a resumed run is in the same stage as the run it resumes.
    Frozen parameters get no gradient, so AdamW leaves them (and their weight decay) alone, and
    DDP, which looks for unused parameters, does not wait for theirs."""
    at = run.train_cfg.freeze_range_at
    inner = run.step_mod.module if run.distributed else run.step_mod
    if isinstance(inner, _TrainStep):
        inner.range_frozen = at > 0 and run.step >= at


def _one_step(run: _Run, method: _Method, batch) -> dict[str, torch.Tensor]:
    batch = {k: (v.to(run.device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
    ctx = torch.autocast(run.device.type, dtype=run.amp_dtype) if run.use_amp else nullcontext()
    with ctx:
        out = method.forward(run.step_mod, batch)
    others = run.memory
    if run.peers is not None:
        others = run.peers.step(out, batch, run.memory, run.train_cfg.peer_gradients)
    losses = method.loss(out, batch, run.model_cfg, run.train_cfg, others)
    total = losses["total"]
    if not torch.isfinite(total):
        raise FloatingPointError(f"loss is {float(total)}; terms: { {k: float(v) for k, v in losses.items()} }")
    opt, scaler, grad_clip = run.opt, run.scaler, run.train_cfg.grad_clip
    opt.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(total).backward()
        if grad_clip > 0:
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(run.model.parameters(), grad_clip)
        scaler.step(opt)
        scaler.update()
    else:
        total.backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(run.model.parameters(), grad_clip)
        opt.step()
    if run.memory is not None:  # after the loss: the memory holds earlier steps' clouds only
        run.memory.push_batch(out[1], out[2], batch)
    return losses


def _reduce_terms(losses: dict[str, torch.Tensor], distributed: bool) -> dict[str, float]:
    names = sorted(k for k, v in losses.items() if torch.is_tensor(v) and v.numel() == 1)
    vec = torch.stack([losses[k].detach().float().reshape(()) for k in names]).cpu()
    if distributed:
        dev = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")
        vec = vec.to(dev)
        dist.all_reduce(vec)
        vec = (vec / dist.get_world_size()).cpu()
    return {k: float(v) for k, v in zip(names, vec)}


def _check_in_sync(model: nn.Module) -> None:
    """DDP keeps replicas equal by construction; a cheap end-of-run check catches a broken setup."""
    with torch.no_grad():
        s = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum().reshape(1).cpu()
        dev = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")
        lo, hi = s.clone().to(dev), s.clone().to(dev)
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
        if not torch.allclose(lo.cpu(), hi.cpu(), rtol=1e-6, atol=1e-6):
            raise RuntimeError(f"DDP replicas diverged (parameter sums {float(lo)} vs {float(hi)})")


class _CsvLog:
    """Appends rows; on resume drops rows past the checkpoint (written after it, then lost)."""

    def __init__(self, path: Path, resume_from: int):
        self.path = path
        self.fields: list[str] | None = None
        kept: list[dict[str, str]] = []
        if resume_from > 0 and path.exists():
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                self.fields = reader.fieldnames
                kept = [r for r in reader if int(r["step"]) <= resume_from]
        self.f = path.open("w", newline="")
        self.w: csv.DictWriter | None = None
        if self.fields:
            self.w = csv.DictWriter(self.f, fieldnames=self.fields)
            self.w.writeheader()
            self.w.writerows(kept)

    def write(self, step: int, epoch: int, lr: float, terms: dict[str, float], elapsed: float) -> None:
        row = {
            "step": step,
            "epoch": epoch,
            "lr": f"{lr:.6g}",
            **{k: f"{v:.6g}" for k, v in terms.items()},
            "elapsed_s": f"{elapsed:.3f}",
        }
        if self.w is None:
            self.fields = list(row)
            self.w = csv.DictWriter(self.f, fieldnames=self.fields)
            self.w.writeheader()
        self.w.writerow({k: row.get(k, "") for k in self.fields})
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _bar_text(terms: dict[str, float], lr: float, epoch: int) -> str:
    return " ".join(f"{k}={v:.4f}" for k, v in terms.items()) + f" lr={lr:.2e} ep={epoch}"
