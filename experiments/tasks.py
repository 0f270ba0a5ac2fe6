"""Table II budgets of each task (demonstrations, Stage-I steps, max horizon).

The env-to-model bridge (TaskIO, model_overrides, the actor's env) lives in ``stream.task_io``.
"""

from __future__ import annotations

import dataclasses

__all__ = ["TaskBudget", "TABLE_II", "budget"]


@dataclasses.dataclass(frozen=True)
class TaskBudget:
    """Table II: the pi0/pi0.5 SFT baseline's budget and ours (Stage I), and the max horizon."""

    sft_demos: int
    sft_steps: int
    stage1_demos: int
    stage1_steps: int
    max_horizon: int


TABLE_II = {
    "tube_rack_loading": TaskBudget(120, 25000, 80, 10000, 150),
    "vial_transfer": TaskBudget(150, 25000, 80, 10000, 250),
    "cuvette_transfer": TaskBudget(200, 30000, 120, 15000, 260),
    "rubber_stopper_insertion": TaskBudget(150, 25000, 80, 5000, 140),
    "alcohol_lamp_extinguishing": TaskBudget(120, 25000, 80, 10000, 120),
    "pipette_tip_attachment": TaskBudget(120, 25000, 60, 5000, 90),
    "bulb_dropper_transfer": TaskBudget(150, 25000, 80, 15000, 150),
    "pipette_transfer_and_ejection": TaskBudget(150, 25000, 120, 15000, 220),
    "tube_brushing": TaskBudget(200, 30000, 120, 15000, 250),
}


def budget(task: str) -> TaskBudget:
    if task not in TABLE_II:
        raise KeyError(f"task {task!r} is not in Table II; known: {sorted(TABLE_II)}")
    return TABLE_II[task]
