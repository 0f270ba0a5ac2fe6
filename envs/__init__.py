"""MJX chemistry-lab tasks (paper Section IV-A, Table II), scripted experts, rollout, simulated operator.

- ``TASKS``: task names; ``make(name, **overrides)`` builds one from its task's ``default_config()``
  with ``overrides`` replacing fields (envs/base.py: State, EnvConfig, Env; envs/arm_env.py: ArmEnv,
  the base every task subclasses).
- ``scripted_expert(name, lateral_error_m=0.0)``: a privileged policy ``(state, rng) -> chunk [H, A]``;
  ``lateral_error_m`` offsets its final alignment by that distance in a random horizontal direction
  (fixed per episode), which is how the tolerance tests show that clearances are real.
- ``rollout(env, policy, rng, num_envs, executed_steps)``: whole batched episodes, first H_e actions
  of each chunk executed; returns success and decision steps per env.
- envs/operator.py: the simulated human operator.

A new task is one file defining an ``ArmEnv`` subclass ``ENV`` (with its ``Config``) and an
``expert(env, params, state, rng)`` function, plus its name in ``_MODULES``.
"""

from __future__ import annotations

import functools
import importlib

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

import robots  # noqa: F401  (first: it silences mujoco-mjx's Warp probe before envs imports mjx)
from robots.mjx_arm import FAULTS

from .arm_env import ArmEnv, ArmInfo
from .base import Env, EnvConfig, State
from .compile import batch_map, tree_where
from .compile import jit as core_jit

_MODULES = {
    "rubber_stopper_insertion": "rubber_stopper_insertion",
    "bulb_dropper_transfer": "bulb_dropper_transfer",
    "tube_brushing": "tube_brushing",
    "vial_transfer": "vial_transfer",
    "pipette_tip_attachment": "pipette_tip_attachment",
    "alcohol_lamp_extinguishing": "alcohol_lamp_extinguishing",
    "cuvette_transfer": "cuvette_transfer",
    "tube_rack_loading": "tube_rack_loading",
    "pipette_transfer_and_ejection": "pipette_transfer_and_ejection",
}
TASKS = tuple(_MODULES)
# Table II tasks of the first batch that have no env yet.
PLANNED = ()


def _module(name: str):
    if name in PLANNED:
        raise NotImplementedError(f"task {name!r} is planned but not implemented yet; available: {list(TASKS)}")
    if name not in _MODULES:
        raise KeyError(f"unknown task {name!r}; known: {list(TASKS)}")
    return importlib.import_module(f".{_MODULES[name]}", __name__)


def make(name: str, **overrides) -> ArmEnv:
    """A new env of task ``name``: its ``default_config()`` with ``overrides`` (render, max_decisions,
    ...) replacing fields; an unknown option raises a TypeError naming it.

    Building one is cheap after the first of its config: envs of one config share their compiled
    functions (envs/compile.py, keyed by the config), never the env objects themselves.
    """
    return _module(name).ENV(**overrides)


def default_config(name: str):
    """Task ``name``'s ``default_config()`` (what ``make(name)`` builds from), without building it."""
    return _module(name).ENV.default_config()


def _expert_policy(name, params, state, rng, env=None, horizon=10):
    return _module(name).expert(env, params, state, rng, horizon=horizon)


def scripted_expert(name: str, lateral_error_m: float = 0.0, *, env: ArmEnv | None = None, horizon: int = 10, **params):
    """Privileged scripted policy for task ``name``: ``(state, rng) -> action chunk [horizon, action_size]``.

    ``params`` override the task's ``DEFAULT_PARAMS`` (e.g. the stopper grasp
    height). It is a jax Partial whose parameters are array leaves, so
    policies that differ only in them share one compiled rollout.
    """
    env = env or make(name)
    mod = _module(name)
    unknown = set(params) - set(getattr(mod, "DEFAULT_PARAMS", {}))
    if unknown:
        raise TypeError(f"{name} expert has no parameters {sorted(unknown)}")
    params = {**getattr(mod, "DEFAULT_PARAMS", {}), **params, "lateral_error_m": lateral_error_m}
    params = {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}
    fn = functools.partial(_expert_policy, name, env=env, horizon=horizon)
    return Partial(_ExpertFn(fn, name, env, horizon), params)


class _ExpertFn:
    """Hashable callable wrapper: jit caches on it by task, env (equal for equal configs) and horizon,
    so the experts of envs built alike share one compiled policy call."""

    def __init__(self, fn, name, env, horizon):
        self.fn, self.key = fn, (name, env, horizon)

    def __call__(self, params, state, rng):
        return self.fn(params, state, rng)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _ExpertFn) and other.key == self.key


def episode(env: ArmEnv, policy, rng, executed_steps: int = 3, max_decisions: int | None = None):
    """One episode (jittable): decisions until done or the horizon; returns (final State, decisions)."""
    max_decisions = max_decisions or env.max_decisions
    k_reset, k_pol = jax.random.split(rng)
    s0 = env.reset(k_reset)

    def cond(c):
        s, t, _ = c
        return (s.done <= 0) & (t < max_decisions)

    def body(c):
        s, t, k = c
        k, sub = jax.random.split(k)
        chunk = policy(s, sub)

        def one(s, a):
            s2 = env.step(s, a)
            return tree_where(s.done > 0, s, s2), None

        s, _ = jax.lax.scan(one, s, chunk[:executed_steps])
        return s, t + 1, k

    s, t, _ = jax.lax.while_loop(cond, body, (s0, jnp.zeros((), jnp.int32), k_pol))
    return s, t


@functools.lru_cache(maxsize=32)  # envs hash by config: envs built alike share the program
def _episode_fn(env, executed_steps):
    def one(policy, k):
        s, t = episode(env, policy, k, executed_steps)
        return {"success": s.success, "decision_steps": t, "metrics": s.metrics}

    return core_jit(jax.vmap(one, in_axes=(None, 0)))


@jax.jit
def call_policy(policy, state, rng):
    return policy(state, rng)


def run_episode(
    env: ArmEnv,
    policy,
    rng,
    executed_steps: int = 3,
    max_decisions: int | None = None,
    operator=None,
    np_rng=None,
    record: bool = False,
):
    """One episode driven from the host (the actor's loop), with an optional operator in the loop.

    ``operator(state, proposal [H, A] numpy, np_rng) -> (intervened, command [H, A])`` may replace
    the policy's chunk. Returns (final State, decisions, records) where records (if ``record`` or an
    operator is given) hold per decision the ``state`` it was taken in, ``intervened``,
    ``proposal`` and ``executed`` (the H_e actions sent to the robot).
    """
    if not isinstance(policy, Partial):
        policy = Partial(policy)
    max_decisions = max_decisions or env.max_decisions
    k_reset, k_pol = jax.random.split(rng)
    s = env.jit_reset(k_reset)
    if operator is not None and hasattr(operator, "reset"):
        operator.reset()
    np_rng = np_rng if np_rng is not None else np.random.default_rng(0)
    records, t = [], 0
    while t < max_decisions and float(s.done) <= 0:
        k_pol, sub = jax.random.split(k_pol)
        chunk = call_policy(policy, s, sub)
        intervened = False
        if operator is not None:
            proposal = np.asarray(chunk)
            intervened, command = operator(s, proposal, np_rng)
            chunk = jnp.asarray(command, jnp.float32)
        executed = chunk[:executed_steps]
        if record or operator is not None:
            records.append(
                {
                    "state": s,
                    "intervened": bool(intervened),
                    "proposal": np.asarray(proposal if operator else chunk),
                    "executed": np.asarray(executed),
                }
            )
        for a in executed:  # the compiled control period every host loop shares (demos, actor)
            s = env.jit_step(s, a)
            if float(s.done) > 0:
                break
        t += 1
    return s, t, records


def rollout(
    env: ArmEnv, policy, rng, num_envs: int = 1, executed_steps: int = 3, mode: str = "auto", batch: int | None = None
) -> dict:
    """Run ``num_envs`` whole episodes of ``policy`` from ``jax.random.split(rng, num_envs)``.

    ``mode``: "vmap" (one vmapped program with a while loop over decisions, for accelerators) or
    "host" (decisions driven from the host with the env's compiled reset/execute; for CPU, where
    XLA runs vmapped MJX about 5x slower per env, and it shares compiled code with
    ``run_episode``); "auto" picks by backend. ``batch``: episodes side by side (default: all of
    them in vmap mode, one at a time in host mode, where a batch shares each decision's policy
    call). Episode i's reset and noise come from key i whatever the batch. Returns ``success``
    [num_envs], ``decision_steps`` [num_envs] and the final ``metrics``.
    """
    if not isinstance(policy, Partial):
        policy = Partial(policy)
    if batch is not None and batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if mode == "auto":
        mode = "host" if jax.default_backend() == "cpu" else "vmap"
    keys = jax.random.split(rng, num_envs)
    if mode == "vmap":
        b = batch or num_envs
        outs = [_episode_fn(env, executed_steps)(policy, keys[i : i + b]) for i in range(0, num_envs, b)]
        return jax.tree.map(lambda *x: jnp.concatenate(x), *outs)
    b = batch or 1
    outs = []
    for i in range(0, num_envs, b):
        if b == 1:
            s, t, _ = run_episode(env, policy, keys[i], executed_steps)
            outs.append({"success": s.success, "decision_steps": jnp.asarray(t, jnp.int32), "metrics": s.metrics})
        else:
            outs += _side_by_side(env, policy, keys[i : i + b], executed_steps, b)
    return jax.tree.map(lambda *x: jnp.stack(x), *outs)


@jax.jit
def _policy_rows(policy, states, rngs):
    return jax.vmap(lambda s, k: policy(s, k))(states, rngs)


def _side_by_side(env: ArmEnv, policy, keys, executed_steps: int, width: int) -> list[dict]:
    """``run_episode`` for each key, the episodes' decisions sharing one batched policy call (always
    ``width`` rows: one compiled shape), each env stepped with its compiled control period."""
    n = len(keys)
    split = [jax.random.split(k) for k in keys]
    states = [env.jit_reset(k_reset) for k_reset, _ in split]
    k_pol = [k for _, k in split]
    t = [0] * n
    alive = [float(s.done) <= 0 for s in states]
    while any(alive):
        subs = []
        for i in range(n):
            if alive[i]:
                k_pol[i], sub = jax.random.split(k_pol[i])
            else:
                sub = k_pol[i]
            subs.append(sub)
        rows = list(range(n)) + [0] * (width - n)
        chunks = np.asarray(
            _policy_rows(
                policy,
                jax.tree.map(lambda *x: jnp.stack(x), *[states[r] for r in rows]),
                jnp.stack([subs[r] for r in rows]),
            )
        )
        for i in range(n):
            if not alive[i]:
                continue
            for a in chunks[i][:executed_steps]:
                states[i] = env.jit_step(states[i], jnp.asarray(a))
                if float(states[i].done) > 0:
                    break
            t[i] += 1
            alive[i] = float(states[i].done) <= 0 and t[i] < env.max_decisions
    return [
        {"success": s.success, "decision_steps": jnp.asarray(ti, jnp.int32), "metrics": s.metrics}
        for s, ti in zip(states, t)
    ]


def stop_reason(state: State) -> str | None:
    """Why the safety layer stopped the robot in this (unbatched) State, or None
    (robots.mjx_arm.guarded_target: a non-finite command or the force/torque stop)."""
    return FAULTS.get(int(state.info["fault"]))


__all__ = [
    "TASKS",
    "ArmEnv",
    "batch_map",
    "ArmInfo",
    "Env",
    "EnvConfig",
    "State",
    "call_policy",
    "default_config",
    "episode",
    "make",
    "rollout",
    "run_episode",
    "scripted_expert",
    "stop_reason",
]
