"""Scripted-expert success over many randomised resets, nominal and with lateral alignment errors.

    python -m experiments.expert_success --tasks=rubber_stopper_insertion,vial_transfer --num_envs=256

For each task: success rate and mean decision steps at lateral_error_m = 0,
0.5x and 2x the task's tolerance (the tolerance is real when 0.5x succeeds
and 2x fails). A task with an angular tolerance about z (``tolerance_rad``:
cuvette_transfer, tube_rack_loading) gets the same multiple of it as a yaw
error, on the axes ``--axes`` names: ``both`` (lateral and yaw together),
``lateral`` or ``yaw``. One compiled rollout per task serves every setting
(the errors are array leaves of the policy). Prints one JSON line per task
and setting.
"""

import json
import time

import jax
import numpy as np
from absl import flags

import envs
from experiments import cli

_TASKS = flags.DEFINE_list("tasks", list(envs.TASKS), "Tasks.")
_NUM_ENVS = flags.DEFINE_integer("num_envs", 64, "Randomised resets per setting.")
_FACTORS = flags.DEFINE_list("factors", ["0", "0.5", "2"], "Lateral errors as multiples of the tolerance.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the resets.")
_AXES = flags.DEFINE_list(
    "axes",
    ["both"],
    "For tasks with an angular tolerance: which errors each factor "
    "scales: both, lateral, yaw (one row per axis setting).",
)


def _errors(env, factor, axes):
    """(lateral_error_m, expert params) for one factor and axis setting."""
    if env.tolerance_rad is None:
        return factor * env.tolerance_m, {}
    lateral = factor * env.tolerance_m if axes in ("both", "lateral") else 0.0
    yaw = factor * env.tolerance_rad if axes in ("both", "yaw") else 0.0
    return lateral, {"yaw_error_rad": yaw}


def main(argv):
    del argv
    bad = set(_AXES.value) - {"both", "lateral", "yaw"}
    if bad:
        raise ValueError(f"--axes: unknown {sorted(bad)}; use both, lateral or yaw")
    for task in _TASKS.value:
        env = envs.make(task)
        axes_list = _AXES.value if env.tolerance_rad is not None else ["lateral"]
        for axes in axes_list:
            for f in map(float, _FACTORS.value):
                if f == 0.0 and axes != axes_list[0]:
                    continue  # no error: the same run whichever axes
                lateral, extra = _errors(env, f, axes)
                policy = envs.scripted_expert(task, lateral, env=env, **extra)
                t0 = time.perf_counter()
                out = jax.tree.map(
                    np.asarray, envs.rollout(env, policy, jax.random.key(_SEED.value), num_envs=_NUM_ENVS.value)
                )
                row = {
                    "task": task,
                    "lateral_error_factor": f,
                    "tolerance_m": env.tolerance_m,
                    "num_envs": _NUM_ENVS.value,
                    "success_rate": float(out["success"].mean()),
                    "mean_decision_steps": float(out["decision_steps"].mean()),
                    "seconds": time.perf_counter() - t0,
                    "device": jax.devices()[0].device_kind,
                }
                if env.tolerance_rad is not None:
                    row.update(
                        axes=axes,
                        tolerance_rad=env.tolerance_rad,
                        lateral_error_m=lateral,
                        yaw_error_rad=extra["yaw_error_rad"],
                    )
                print(json.dumps(row), flush=True)


if __name__ == "__main__":
    cli.run(main)
