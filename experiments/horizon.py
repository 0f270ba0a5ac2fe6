"""The action-horizon study (the paper's analysis of executed horizons).

For each task, one set of Stage-I demonstrations (the task's own H_e, Table II's count), then
one Stage-I policy per executed horizon H_e: trained on chunks that start at its decision
steps (every H_e control steps), evaluated in autonomous trials executing H_e steps of each
chunk, with episodes kept at the task's length in control steps. Each row: the success rate
with its Wilson interval, and the relative action-prediction RMSE over the executed steps
against the demonstrations (``stage1.action_fit``'s ``rel_rmse_executed``, in the model's
normalised action space of its own frame). Step-wise deltas at every H_e in ``horizons``;
chunk-wise deltas (each arm delta relative to the chunk's start, ``TaskIO(action_frame=
"chunk")``; the env still executes the differenced steps) at each H_e in ``chunk_horizons``.
"""

from __future__ import annotations

import csv
import io
import json
import os

from acob.atomic import atomic_write
from experiments.layout import TrainLayout
from experiments.pipeline import DEMO_SEED, TrainConfig, collect_demos, train
from experiments.tasks import budget

__all__ = ["HORIZON_TASKS", "HORIZONS", "CHUNK_HORIZONS", "horizon_study"]

HORIZON_TASKS = ("rubber_stopper_insertion", "vial_transfer", "tube_brushing")
HORIZONS = (1, 2, 3, 5, 10)
CHUNK_HORIZONS = (3,)
COLUMNS = (
    "task",
    "action_frame",
    "executed_steps",
    "successes",
    "trials",
    "autonomous_success_rate",
    "wilson_low",
    "wilson_high",
    "rel_rmse_executed",
    "run",
)


def horizon_study(
    out: str,
    tasks=HORIZON_TASKS,
    horizons=HORIZONS,
    chunk_horizons=CHUNK_HORIZONS,
    *,
    preset: str = "small",
    eval_trials: int = 20,
    il_steps: int | None = None,
    num_demos: int | None = None,
    seed: int = 0,
    log=print,
) -> list[dict]:
    """Runs (or resumes: every run directory is a resumable ``experiments.train`` run) the study;
    writes ``horizon.json`` and ``horizon.csv`` under ``out`` after each run; returns the rows."""
    rows = []
    for task in tasks:
        demos = os.path.join(out, task, "demos")
        collect_demos(task, demos, num_demos or budget(task).stage1_demos, seed=seed + DEMO_SEED, log=log)
        for frame, he in [("step", h) for h in horizons] + [("chunk", h) for h in chunk_horizons]:
            run = os.path.join(out, task, f"he{he}" if frame == "step" else f"chunk_he{he}")
            tc = TrainConfig(
                task=task,
                preset=preset,
                robot_minutes=0.0,
                demos=demos,
                num_demos=num_demos,
                il_steps=il_steps,
                eval_trials=eval_trials,
                executed_steps=int(he),
                seed=seed,
                action_frame=frame,
                action_power=1.0,
            )  # the study as measured: linear maps
            train(run, tc, log=log)
            with open(TrainLayout(run).stage1_fit) as f:
                fit = json.load(f)
            with open(TrainLayout(run).eval_stage1) as f:
                ev = json.load(f)
            rows.append(
                {
                    "task": task,
                    "action_frame": frame,
                    "executed_steps": int(he),
                    "successes": ev["successes"],
                    "trials": ev["trials"],
                    "autonomous_success_rate": ev["autonomous_success_rate"],
                    "wilson_low": ev["wilson_low"],
                    "wilson_high": ev["wilson_high"],
                    "rel_rmse_executed": fit["rel_rmse_executed"],
                    "run": os.path.relpath(run, out),
                }
            )
            _write(out, rows)
            log(
                f"horizon study: {task} {frame}-wise H_e={he}: {ev['successes']}/{ev['trials']}, "
                f"relative RMSE {fit['rel_rmse_executed']:.3f}"
            )
    return rows


def _write(out: str, rows: list[dict]) -> None:
    atomic_write(os.path.join(out, "horizon.json"), json.dumps(rows, indent=1))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows(rows)
    atomic_write(os.path.join(out, "horizon.csv"), buf.getvalue())
