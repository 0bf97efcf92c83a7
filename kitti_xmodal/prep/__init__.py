"""Preparation of the label store: plan -> blocks -> finalise, on any executor.

`plan` holds what a run will do, `tasks` the work units workers run, `run` the driver that leads
them (`prepare`), `inputs` the check of the inputs against the store's record, `options` what a
run is asked (`PrepOptions`) and what it reports (`PrepResult`).
"""

from .executors import DaskExecutor, InlineExecutor, ProcessPoolExecutorAdapter, make_executor
from .options import PrepOptions, PrepResult
from .plan import Plan, SequencePlan, estimate, plan_only
from .run import prepare

__all__ = [
    "DaskExecutor",
    "InlineExecutor",
    "Plan",
    "PrepOptions",
    "PrepResult",
    "ProcessPoolExecutorAdapter",
    "SequencePlan",
    "estimate",
    "make_executor",
    "plan_only",
    "prepare",
]
