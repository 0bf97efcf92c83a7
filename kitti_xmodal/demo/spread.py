"""How far one demo run can be trusted: the recall the demo's recipe reached over training seeds and
held-out towns (`benchmarks/bench_learning.py`, docs/experiments.md E17, E20-E22, E25, E28), set beside the run.

One checkpoint is one draw: two training seeds of the same recipe differ by up to 8 points of R@1 on
the same town (E17, E20), and the towns differ more than the seeds. The report prints the measured spread so
that a reader does not take the demo's single run for the recipe's recall.
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import DemoConfig


@dataclass(frozen=True)
class TownSpread:
    """Recall (R@1, R@5, R@10 as fractions) of each training seed on one held-out town."""

    town: str
    description: str
    runs: tuple[tuple[float, float, float], ...]
    chance: tuple[float, float, float]

    def mean(self) -> tuple[float, ...]:
        return tuple(sum(r[k] for r in self.runs) / len(self.runs) for k in range(3))

    def low_high(self, k: int) -> tuple[float, float]:
        values = [r[k] for r in self.runs]
        return min(values), max(values)


#: Measured by `benchmarks/bench_learning.py`'s protocol (2026-12-25, 2-core AMD EPYC, docs/experiments.md
#: E25 and E28): the default DemoConfig's training (two processes of batch 4, each meeting the
#: other's clouds), seeds 0, 1 and 2, evaluated without random yaw; town A is the demo's own test
#: town (its route with hills, seed 29, sequence 16), B the same route level with seed 31, C to F
#: towns along real KITTI routes.
RECIPE_SPREAD = (
    TownSpread(
        "A",
        "the demo's own test town",
        ((0.2033, 0.5017, 0.6167), (0.2283, 0.4700, 0.5750), (0.2267, 0.4300, 0.5600)),
        (0.0629, 0.2780, 0.4798),
    ),
    TownSpread(
        "B",
        "the same route level, seed 31",
        ((0.2650, 0.4367, 0.5567), (0.2467, 0.4317, 0.5383), (0.1950, 0.3617, 0.4933)),
        (0.0629, 0.2780, 0.4799),
    ),
    TownSpread(
        "C",
        "the real KITTI-07 route, seed 53",
        ((0.2150, 0.4000, 0.5300), (0.2633, 0.5017, 0.6483), (0.3483, 0.5483, 0.7217)),
        (0.0510, 0.2278, 0.3990),
    ),
    TownSpread(
        "D",
        "the real KITTI-05 route, seed 67",
        ((0.3333, 0.4867, 0.6167), (0.3400, 0.5967, 0.6917), (0.1950, 0.4033, 0.5717)),
        (0.0505, 0.2267, 0.3991),
    ),
    TownSpread(
        "E",
        "the real KITTI-00 route, seed 71",
        ((0.4700, 0.6700, 0.7833), (0.3750, 0.5750, 0.6867), (0.3433, 0.5517, 0.6600)),
        (0.0598, 0.2582, 0.4386),
    ),
    TownSpread(
        "F",
        "the real KITTI-08 route, seed 73",
        ((0.2917, 0.5017, 0.6433), (0.1950, 0.3900, 0.5150), (0.2167, 0.4233, 0.5517)),
        (0.0409, 0.1845, 0.3281),
    ),
)
#: The CPU and the number of seeds behind RECIPE_SPREAD, for the report's sentence.
SPREAD_SOURCE = (
    "3 training seeds on a 2-core AMD EPYC, by `benchmarks/bench_learning.py`; docs/experiments.md, E25 and E28"
)


def same_recipe(cfg: DemoConfig) -> bool:
    """Whether ``cfg`` trains as the default demo does (what RECIPE_SPREAD measured) and tests on its town."""
    d = DemoConfig()

    def towns(c: DemoConfig) -> tuple:
        drive = (c.train_step,) if c.train_route == "drive" else ()
        return (
            c.train_towns,
            c.train_frames,
            c.train_seed,
            c.train_route,
            tuple(c.train_attitudes),
            c.test_attitude,
            c.test_frames,
            c.test_seed,
        ) + drive

    same_towns, default_towns = towns(cfg), towns(d)
    return (
        same_towns == default_towns
        and cfg.train_processes == d.train_processes  # each process's batch: another count, another step
        and cfg.train_configs()[1].steps == d.train_configs()[1].steps
        and (_without_seed(cfg) == _without_seed(d))
    )


def _without_seed(cfg: DemoConfig):
    model, train = cfg.train_configs()
    return model, train.to_dict() | {"seed": None}


def spread_lines(cfg: DemoConfig, trained: dict) -> list[str]:
    """The report's section: the recipe's spread per town, and where this run's R@1 falls on town A."""
    pc = lambda v: f"{100 * v:.1f}"  # noqa: E731
    rows = []
    for t in RECIPE_SPREAD:
        lo, hi = t.low_high(0)
        rows.append(
            f"| {t.town}: {t.description} | "
            + " | ".join(" / ".join(pc(v) for v in run) for run in t.runs)
            + f" | {' / '.join(pc(v) for v in t.mean())} | {pc(lo)}-{pc(hi)} | {' / '.join(pc(v) for v in t.chance)} |"
        )
    seeds = " | ".join(f"seed {i}" for i in range(len(RECIPE_SPREAD[0].runs)))
    lines = [
        "## How far one run goes",
        "",
        f"The recipe's recall over training seeds and held-out towns ({SPREAD_SOURCE}); R@1 / R@5 / R@10 in %:",
        "",
        f"| town | {seeds} | mean | R@1 range | random ranking |",
        "|---|" + "---|" * (len(RECIPE_SPREAD[0].runs) + 3),
        *rows,
        "",
    ]
    lo, hi = RECIPE_SPREAD[0].low_high(0)
    r1 = trained["R@1"]
    if not same_recipe(cfg):
        return lines + [
            "This run's settings differ from the measured recipe, so the spread is for comparison only.",
            "",
        ]
    elif lo <= r1 <= hi:
        where = f"This run's R@1 ({pc(r1)}%) lies within the range measured on town A ({pc(lo)}-{pc(hi)}%)."
    else:
        side = "above" if r1 > hi else "below"
        where = f"This run's R@1 ({pc(r1)}%) lies {side} the range measured on town A ({pc(lo)}-{pc(hi)}%)."
    return lines + [where + " A single run is one draw of this spread.", ""]
