"""Learning-rate schedules: the epoch-wise step decay, or a warmup and cosine stepped every step.

A short run on little data cannot afford a flat lr: the held-out recall of a flat-lr run swings
by up to 15 points of R@5 between checkpoints 200 steps apart (docs/experiments.md, E9). A
linear warmup keeps the first, largest gradients of fresh weights from throwing them far, and a
cosine decay to the last step lets the weights settle instead of ending wherever the last noisy
batches left them.
"""

from __future__ import annotations

import math

import torch

from .config import TrainConfig


class CosineWithWarmup:
    """lr factor of step s (0-based): (s + 1) / warmup during the warmup, then
    min + (1 - min) (1 + cos(π p)) / 2 with p the share of the remaining steps done."""

    def __init__(self, warmup: int, total: int, min_ratio: float):
        self.warmup, self.total, self.min_ratio = int(warmup), int(total), float(min_ratio)

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / self.warmup
        rest = max(1, self.total - self.warmup)
        p = min(1.0, (step - self.warmup) / rest)
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * p))


def build_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig, total_steps: int):
    """(scheduler, per_step): the schedule of ``cfg.lr_schedule`` and whether it steps every step (else every epoch)."""
    if cfg.lr_schedule == "cosine":
        return torch.optim.lr_scheduler.LambdaLR(
            opt, CosineWithWarmup(cfg.warmup_steps, total_steps, cfg.lr_min_ratio)
        ), True
    return torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma), False
