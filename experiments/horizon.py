"""The action-horizon study (the paper's analysis of executed horizons), step-wise deltas.

For each task, one set of Stage-I demonstrations (the task's own H_e, Table II's count), then
one Stage-I policy per executed horizon H_e: trained on chunks that start at its decision
steps (every H_e control steps), evaluated in autonomous trials executing H_e steps of each
chunk, with episodes kept at the task's length in control steps. Each row: the success rate
with its Wilson interval, and the relative action-prediction RMSE over the executed steps
against the demonstrations (``stage1.action_fit``'s ``rel_rmse_executed``).

Not here yet: the chunk-wise delta parametrisation (each action relative to the chunk's start).
"""

from __future__ import annotations

import csv
import io
import json
import os

from acob.atomic import atomic_write
from experiments.pipeline import TrainConfig, collect_demos, train
from experiments.tasks import budget

__all__ = ["HORIZON_TASKS", "HORIZONS", "horizon_study"]

HORIZON_TASKS = ("rubber_stopper_insertion", "vial_transfer", "tube_brushing")
HORIZONS = (1, 2, 3, 5, 10)
COLUMNS = ("task", "executed_steps", "successes", "trials", "autonomous_success_rate", "wilson_low",
           "wilson_high", "rel_rmse_executed", "run")


def horizon_study(out: str, tasks=HORIZON_TASKS, horizons=HORIZONS, *, preset: str = "small",
                  eval_trials: int = 20, il_steps: int | None = None, num_demos: int | None = None,
                  seed: int = 0, log=print) -> list[dict]:
    """Runs (or resumes: every run directory is a resumable ``experiments.train`` run) the study;
    writes ``horizon.json`` and ``horizon.csv`` under ``out`` after each run; returns the rows."""
    rows = []
    for task in tasks:
        demos = os.path.join(out, task, "demos")
        collect_demos(task, demos, num_demos or budget(task).stage1_demos, seed=seed + 7919, log=log)
        for he in horizons:
            run = os.path.join(out, task, f"he{he}")
            tc = TrainConfig(task=task, preset=preset, robot_minutes=0.0, demos=demos, num_demos=num_demos,
                             il_steps=il_steps, eval_trials=eval_trials, executed_steps=int(he), seed=seed)
            res = train(run, tc, log=log)
            with open(os.path.join(run, "stage1_fit.json")) as f:
                fit = json.load(f)
            with open(os.path.join(run, "eval_stage1.json")) as f:
                ev = json.load(f)
            rows.append({"task": task, "executed_steps": int(he), "successes": ev["successes"],
                         "trials": ev["trials"], "autonomous_success_rate": ev["autonomous_success_rate"],
                         "wilson_low": ev["wilson_low"], "wilson_high": ev["wilson_high"],
                         "rel_rmse_executed": fit["rel_rmse_executed"], "run": os.path.relpath(run, out)})
            del res
            _write(out, rows)
            log(f"horizon study: {task} H_e={he}: {ev['successes']}/{ev['trials']}, "
                f"relative RMSE {fit['rel_rmse_executed']:.3f}")
    return rows


def _write(out: str, rows: list[dict]) -> None:
    atomic_write(os.path.join(out, "horizon.json"), json.dumps(rows, indent=1))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows(rows)
    atomic_write(os.path.join(out, "horizon.csv"), buf.getvalue())
