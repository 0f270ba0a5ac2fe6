"""Scripted-expert success over many randomised resets, nominal and with lateral alignment errors.

    python -m experiments.expert_success --tasks=rubber_stopper_insertion,vial_transfer --num_envs=256

For each task: success rate and mean decision steps at lateral_error_m = 0,
0.5x and 2x the task's tolerance (the tolerance is real when 0.5x succeeds
and 2x fails). One compiled rollout per task serves all three (the error is
an array leaf of the policy). Prints one JSON line per task and setting.
"""

import json
import time

import jax
import numpy as np
from absl import flags

from experiments import cli

import envs

_TASKS = flags.DEFINE_list("tasks", list(envs.TASKS), "Tasks.")
_NUM_ENVS = flags.DEFINE_integer("num_envs", 64, "Randomised resets per setting.")
_FACTORS = flags.DEFINE_list("factors", ["0", "0.5", "2"], "Lateral errors as multiples of the tolerance.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the resets.")


def main(argv):
    del argv
    for task in _TASKS.value:
        env = envs.make(task)
        for f in map(float, _FACTORS.value):
            policy = envs.scripted_expert(task, f * env.tolerance_m, env=env)
            t0 = time.perf_counter()
            out = jax.tree.map(np.asarray, envs.rollout(env, policy, jax.random.key(_SEED.value),
                                                        num_envs=_NUM_ENVS.value))
            print(json.dumps({"task": task, "lateral_error_factor": f, "tolerance_m": env.tolerance_m,
                              "num_envs": _NUM_ENVS.value, "success_rate": float(out["success"].mean()),
                              "mean_decision_steps": float(out["decision_steps"].mean()),
                              "seconds": time.perf_counter() - t0, "device": jax.devices()[0].device_kind}),
                  flush=True)


if __name__ == "__main__":
    cli.run(main)
