"""The learning-rate schedules against their closed forms, stepped as the training loop steps them."""

from __future__ import annotations

import math

import pytest
import torch

from kitti_xmodal.train.config import TrainConfig
from kitti_xmodal.train.schedule import build_scheduler


def _lrs(cfg: TrainConfig, total: int, steps_per_epoch: int) -> list[float]:
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=cfg.lr)
    sched, per_step = build_scheduler(opt, cfg, total)
    out = []
    for step in range(1, total + 1):
        out.append(opt.param_groups[0]["lr"])  # the lr step `step` runs with
        opt.step()
        if per_step or step % steps_per_epoch == 0:
            sched.step()
    return out


def test_cosine_with_warmup_follows_its_closed_form():
    cfg = TrainConfig(lr=1e-3, lr_schedule="cosine", warmup_steps=10, lr_min_ratio=0.1, steps=110)
    lrs = _lrs(cfg, 110, 7)
    for s, lr in enumerate(lrs):  # s: steps done before this one
        if s < 10:
            want = 1e-3 * (s + 1) / 10
        else:
            p = (s - 10) / 100
            want = 1e-3 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * p)))
        assert lr == pytest.approx(want, rel=1e-9), s
    assert lrs[9] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(
        1e-3 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.99)))
    )


def test_the_step_schedule_decays_once_per_lr_step_epochs():
    cfg = TrainConfig(lr=1e-3, lr_step_epochs=2, lr_gamma=0.5, steps=30)
    lrs = _lrs(cfg, 30, 5)  # 5 steps an epoch: the lr halves every 10 steps
    assert lrs == pytest.approx([1e-3 * 0.5 ** (s // 10) for s in range(30)])


def test_schedule_settings_are_checked():
    with pytest.raises(ValueError, match="lr_schedule='linear' must be 'step' or 'cosine'"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="lr_min_ratio"):
        TrainConfig(lr_min_ratio=1.5)
    with pytest.raises(ValueError, match="memory_size"):
        TrainConfig(memory_size=-1)
