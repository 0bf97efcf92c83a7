"""Preparation of the label store: plan -> blocks -> finalise, on any executor."""

from .executors import DaskExecutor, InlineExecutor, ProcessPoolExecutorAdapter, make_executor
from .pipeline import Plan, SequencePlan, estimate, plan_only, prepare

__all__ = [
    "DaskExecutor",
    "InlineExecutor",
    "Plan",
    "ProcessPoolExecutorAdapter",
    "SequencePlan",
    "estimate",
    "make_executor",
    "plan_only",
    "prepare",
]
