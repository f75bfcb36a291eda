"""Stage dispatch: `STAGES[stage](job, layout, ctx) -> StageOutput`.

Each stage resolves its inputs from its dependencies' artifact folders, calls the pure job
function and returns result rows; it writes its own artifacts into its own folder.
"""

from __future__ import annotations

from collections.abc import Callable

from store.layout import Layout
from workers.job import Job
from workers.stages.common import StageContext, StageOutput, dep_dir, predictor, resolve_device
from workers.stages.control import stage_control, stage_reference_control
from workers.stages.models import stage_evaluate, stage_finetune, stage_probe, stage_toy_data, stage_train
from workers.stages.policy import stage_collect, stage_train_policy

__all__ = ["STAGES", "StageContext", "StageOutput", "dep_dir", "predictor", "resolve_device"]

STAGES: dict[str, Callable[[Job, Layout, StageContext], StageOutput]] = {
    "control": stage_control,
    "reference_control": stage_reference_control,
    "finetune": stage_finetune,
    "train_policy": stage_train_policy,
    "collect": stage_collect,
    "evaluate": stage_evaluate,
    "toy_data": stage_toy_data,
    "train": stage_train,
    "probe": stage_probe,
}
