"""The end-to-end demonstration behind `make demo` / `xmodal-demo`.

    synthesise several small training towns and a longer held-out test town (other seeds, other route)
      -> prepare both label stores -> train the `tiny` preset on the training towns
      -> evaluate trained and untrained weights on the held-out town, with and without random yaw
      -> DEMO_OUT/report.md (table, recall plot, retrieval examples, loss curve, stage times)

With ``compare`` (``xmodal-demo --compare``) the LIP-Loc-style single-view baseline
(`kitti_xmodal.model.liploc`) is trained too, on the same store with the same steps and seed,
and the report gains the paper's Table II on these towns: both methods' recall with and without
random yaw. ``xmodal-demo --kitti360`` runs the paper's Table III instead (`.kitti360`).

Every stage writes into its own folder of ``out`` and leaves a stamp holding the settings it ran
with; a rerun with the same settings reuses finished stages (`.runner`).

Towns: the training towns are sequences 00, 01, ... of one KITTI-layout folder, one seed each
(seeds train_seed, train_seed + 1, ...), so each has its own buildings, cars and light. Many
small towns teach more than one long town of the same frame count: a model trained on one town
learns that town (docs/experiments.md, E3-E4). Because the towns are different places,
training counts every other town's clouds as far negatives (``loss_distinct_sequences``), which
would be wrong for real KITTI. The test town is longer than a training town so that the random
ranking's recall stays low: in a 200-frame town a fifth of all clouds lie within 10 m of a query,
and random lists already reach R@10 near 90%. Its route differs from the training towns' too
(`.routes`).

Modules: `.config` (DemoConfig, ABLATIONS), `.routes` (the held-out route), `.runner` (the stage
runner), `.stages` (the stages and `DEMO_STAGES`), `.run` (`run_demo`), `.report` (report.md,
summary.json), `.kitti360` (the KITTI-360 demo).
"""

from .config import ABLATIONS, COMPARE_BASELINE, Ablation, DemoConfig
from .report import comparison_table
from .routes import held_out_route
from .run import run_demo
from .stages import DEMO_STAGES

__all__ = [
    "ABLATIONS",
    "COMPARE_BASELINE",
    "DEMO_STAGES",
    "Ablation",
    "DemoConfig",
    "comparison_table",
    "held_out_route",
    "run_demo",
]
