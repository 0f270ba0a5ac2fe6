"""Each task's test env and its episodes, computed once per worker and shared by the task contract
(tests/test_envs_tasks.py) and the task's own file (tests/test_envs_<task>.py).

conftest.py puts every test of one task (both modules, and test_envs_operator.py for the
stopper) in one xdist group, so they run in one process: one compile of each task's reset and
execute, and one run of each episode below, whichever test asks first.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import jax
import numpy as np

import envs
from envs.cameras import ExpertEpisode, expert_episode
from envs.operator import SimulatedOperator


@dataclass(frozen=True)
class Case:
    """How a task is tested: its env's decision cap (None: the task's default), the expert's
    errors at half and twice the tolerance (factors of ``tolerance_m`` for ``*_m`` keywords and of
    ``tolerance_rad`` for ``*_rad``), episodes per check, and the operator's episodes' seeds."""

    cap: int | None
    n: int = 1
    half: dict = field(default_factory=lambda: {"lateral_error_m": 0.5})
    twice: dict = field(default_factory=lambda: {"lateral_error_m": 2.0})
    twice_decisions: int | None = None  # a shorter cap where the 2x failure shows before the env's
    rescue_seeds: tuple = ((0, 0),)  # (episode key, operator rng) of each operator episode
    cameras_at_critical: bool = False  # camera checks at the last critical state, not 3 before the end


CASES = {  # heaviest first: conftest hands the groups out in this order
    "tube_brushing": Case(cap=90, twice_decisions=45),  # the tip reaches the mouth by decision 30
    "vial_transfer": Case(cap=140),  # the operator rescue of key 0 takes 118 decisions
    "bulb_dropper_transfer": Case(cap=60, twice_decisions=40, rescue_seeds=((1, 0),)),
    # the expert needs 39-52 decisions; at 2x the tip stands on the source's rim by decision 15
    "pipette_transfer_and_ejection": Case(cap=70, twice_decisions=35, cameras_at_critical=True),
    "rubber_stopper_insertion": Case(cap=60, n=2),
    "alcohol_lamp_extinguishing": Case(cap=None, n=2, rescue_seeds=((0, 0), (1, 1))),
    "pipette_tip_attachment": Case(cap=None, n=2, twice_decisions=30),  # on the rim by decision 15
    "cuvette_transfer": Case(
        cap=130, half={"lateral_error_m": 0.5, "yaw_error_rad": 0.5}, twice={"yaw_error_rad": 2.0}
    ),
    "tube_rack_loading": Case(
        cap=None, half={"lateral_error_m": 0.5, "yaw_error_rad": 0.5}, twice={"yaw_error_rad": 2.0}
    ),
}


def expert_kwargs(env, factors: dict) -> dict:
    """Expert keywords in env units: ``*_m`` factors times the tolerance, ``*_rad`` times the angular one."""
    return {k: f * (env.tolerance_rad if k.endswith("_rad") else env.tolerance_m) for k, f in factors.items()}


@functools.cache
def env(task: str):
    cap = CASES[task].cap
    return envs.make(task) if cap is None else envs.make(task, max_decisions=cap)


@functools.cache
def half(task: str) -> tuple[ExpertEpisode, ...]:
    """The expert at half the tolerance: ``n`` recorded episodes (states and camera frames)."""
    e, c = env(task), CASES[task]
    return tuple(expert_episode(e, 0, num_envs=c.n, index=i, **expert_kwargs(e, c.half)) for i in range(c.n))


@functools.cache
def twice(task: str) -> tuple:
    """The expert at twice the tolerance: ``n`` episodes, each (final state, decisions), from the keys
    ``envs.rollout(..., jax.random.key(0), num_envs=n)`` gives its episodes."""
    e, c = env(task), CASES[task]
    bad = envs.scripted_expert(task, env=e, **expert_kwargs(e, c.twice))
    out = []
    for k in jax.random.split(jax.random.key(0), c.n):
        s, T, _ = envs.run_episode(e, bad, k, max_decisions=c.twice_decisions)
        out.append((s, T))
    return tuple(out)


@functools.cache
def rescue(task: str, key: int, rng: int):
    """The twice-tolerance expert with the task's simulated operator in the loop:
    (final state, decisions, records, the operator)."""
    e, c = env(task), CASES[task]
    bad = envs.scripted_expert(task, env=e, **expert_kwargs(e, c.twice))
    op = SimulatedOperator(e)
    s, T, rec = envs.run_episode(e, bad, jax.random.key(key), operator=op, np_rng=np.random.default_rng(rng))
    return s, T, rec, op
