"""Simulation throughput of one task: physics steps/s and decision steps/s for the batched env.

    python -m experiments.bench_sim --task=rubber_stopper_insertion --num_envs=1024

One decision step = H_e control periods (env.step, 15 Hz), each ``substeps``
physics steps. The batch runs as one vmapped program (``--mode=vmap``,
default), or, for comparison on CPU, as a sequential lax.map over envs
(``--mode=map``), which XLA CPU runs much faster per env than vmap. Actions
are small random deltas (the controller, contacts and solver do the same
work as under a policy). Prints one JSON line.
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
from absl import flags

import envs
from envs.compile import batch_map
from experiments import cli

FLAGS = flags.FLAGS
flags.DEFINE_string("task", "rubber_stopper_insertion", "task name (envs.TASKS)")
flags.DEFINE_integer("num_envs", 16, "batch size")
flags.DEFINE_integer("decisions", 3, "timed decision steps per repeat")
flags.DEFINE_integer("repeats", 3, "timed repeats after the compiling call")
flags.DEFINE_integer("executed_steps", 3, "control periods per decision step (H_e)")
flags.DEFINE_enum("mode", "vmap", ["vmap", "map"], "batching of envs")


def main(_):
    env = envs.make(FLAGS.task)
    n, k = FLAGS.num_envs, FLAGS.decisions * FLAGS.executed_steps

    def one(state, key):
        acts = 0.002 * jax.random.normal(key, (k, env.action_size))
        acts = acts.at[:, 6::7].set(0.0) if env.action_size % 7 == 0 else acts
        return env.execute(state, acts)

    reset = jax.jit(lambda keys: batch_map(env.reset, keys, mode=FLAGS.mode))
    run = jax.jit(lambda s, keys: batch_map(one, s, keys, mode=FLAGS.mode))
    keys = jax.random.split(jax.random.key(0), n)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(keys))
    t_reset = time.perf_counter() - t0
    t0 = time.perf_counter()
    state = jax.block_until_ready(run(state, keys))
    t_compile = time.perf_counter() - t0
    times = []
    for r in range(FLAGS.repeats):
        ks = jax.random.split(jax.random.key(r + 1), n)
        t0 = time.perf_counter()
        state = jax.block_until_ready(run(state, ks))
        times.append(time.perf_counter() - t0)
    dt = min(times)
    physics = n * k * env.substeps / dt
    print(
        json.dumps(
            {
                "task": FLAGS.task,
                "num_envs": n,
                "mode": FLAGS.mode,
                "backend": jax.default_backend(),
                "device": str(jax.devices()[0].device_kind),
                "substeps": env.substeps,
                "timestep": env.timestep,
                "executed_steps": FLAGS.executed_steps,
                "physics_steps_per_s": round(physics, 1),
                "control_steps_per_s": round(n * k / dt, 2),
                "decision_steps_per_s": round(n * FLAGS.decisions / dt, 3),
                "realtime_factor": round(physics * env.timestep / n, 3),
                "seconds_per_repeat": round(dt, 3),
                "reset_compile_s": round(t_reset, 1),
                "step_compile_s": round(t_compile, 1),
                "ncon": int(jnp.size(state.data._impl.contact.dist) // n) if hasattr(state.data, "_impl") else None,
            }
        )
    )


if __name__ == "__main__":
    cli.run(main)
