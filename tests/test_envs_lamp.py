"""Alcohol lamp extinguishing: what is special to it (tests/test_envs_tasks.py checks what every task
must do, on the same env and episodes, tests/env_cases.py): its constants and reset ranges,
contact penetration, the success predicate, how 0.5x and 2x the tolerance end (2x jams the cap on
the collar), tipping the lamp fails, the keyboard operator's two rescues.

One env config (the task's defaults) and one compiled reset/step serve every episode here (expert
parameters are array leaves, the operator drives the same env). The expert seats the cap in
about 40 decisions.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import alcohol_lamp_extinguishing as ale
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "alcohol_lamp_extinguishing"


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


def test_constants_and_reset_ranges(env):
    assert NAME in envs.TASKS and env.platform == "ur5e_pgi" and env.instruction
    assert env.max_decisions == 120 and env.tolerance_m == 1e-3 and env.variation_m == (0.4, 0.4)
    assert env.state_size == 19 and env.action_size == 7 and env.substeps == 33
    c, half = np.asarray(ale.REGION_CENTER), np.asarray(env.variation_m) / 2
    for k in jax.random.split(jax.random.key(2), 3):
        s = env.jit_reset(k)
        q = np.asarray(s.data.qpos)
        lamp, cap = q[env.lamp_q : env.lamp_q + 3], q[env.cap_q : env.cap_q + 3]
        assert np.all(np.abs(lamp[:2] - c) <= half + 1e-6) and np.all(np.abs(cap[:2] - c) <= half + 1e-6)
        assert np.linalg.norm(lamp[:2] - cap[:2]) > 0.12
        assert abs(lamp[2] - env.table_z) < 1e-6 and abs(cap[2] - env.table_z) < 1e-6
        assert float(s.success) == 0 and float(s.done) == 0


# -- C MuJoCo on the env's own model -------------------------------------------------
def _settle(env, cap_xyz, seconds=0.5, push=0.0):
    """Arm held by gravity compensation, lamp at (0.1, 0.15) on the table, cap placed; the cap pushed
    down with ``push`` N; max contact penetration after 0.2 s."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.lamp_q : env.lamp_q + 7] = [0.1, 0.15, env.table_z, 1, 0, 0, 0]
    d.qpos[env.cap_q : env.cap_q + 7] = [*cap_xyz, 1, 0, 0, 0]

    def press(i, d):  # ramped in over 0.1 s: a push, not a drop
        d.xfrc_applied[env.cap_b, 2] = -push * min(1.0, i * m.opt.timestep / 0.1)

    return settle(env, m, d, seconds, press), d


def test_resting_penetration_well_below_tolerance(env):
    tol = env.tolerance_m
    seated = (0.1, 0.15, env.table_z + ale.COLLAR_Z - ale.ROOF_Z + 1e-5)
    pen, d = _settle(env, seated)
    assert d.ncon > 0 and pen < 0.05 * tol
    pen, d = _settle(env, seated, push=10.0)  # pressed on with 10 N
    assert pen < 0.2 * tol
    assert abs(d.qpos[env.lamp_q + 2] - env.table_z) < 0.2 * tol  # the lamp's base not sunk into the table
    pen, d = _settle(env, (-0.1, 0.15, env.table_z + 1e-5))  # standing on its feet on the table
    assert pen < 0.05 * tol and d.xmat[env.cap_b][8] > 0.9999


# -- the success predicate, on hand-placed states -------------------------------------
def _placed(env, offset=(0.0, 0.0, 0.0), tilt=0.0, lamp_tilt=0.0):
    """Host data with the cap seated on the lamp (offset in the lamp frame, m), tilted about x."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.lamp_q : env.lamp_q + 7] = [0.05, 0.2, env.table_z, np.cos(lamp_tilt / 2), np.sin(lamp_tilt / 2), 0, 0]
    mujoco.mj_kinematics(m, d)
    Rl = d.xmat[env.lamp_b].reshape(3, 3)
    p = d.xpos[env.lamp_b] + Rl @ (np.array([0.0, 0.0, ale.COLLAR_Z - ale.ROOF_Z]) + offset)
    d.qpos[env.cap_q : env.cap_q + 7] = [*p, np.cos(tilt / 2), np.sin(tilt / 2), 0, 0]
    mujoco.mj_kinematics(m, d)
    return SimpleNamespace(
        site_xpos=d.site_xpos.copy(),
        site_xmat=d.site_xmat.reshape(-1, 3, 3).copy(),
        xmat=d.xmat.reshape(-1, 3, 3).copy(),
        xpos=d.xpos.copy(),
        ten_length=d.ten_length.copy(),
    )


def test_success_is_geometric(env):
    info = {"jammed": jnp.zeros((), bool)}

    def ok(d, **kw):
        return bool(env.success(d, {**info, **kw}))

    tol = env.tolerance_m
    assert ok(_placed(env)) and ok(_placed(env, (0.8 * tol, 0.0, 0.0)))
    assert not ok(_placed(env, (0.0, 1.2 * tol, 0.0)))  # off the lamp's axis
    assert not ok(_placed(env, (0.0, 0.0, ale.ROOF_Z - ale.DEPTH_OK + 5e-4)))  # not seated
    assert not ok(_placed(env, tilt=0.3))  # cocked on the collar
    assert not ok(_placed(env), jammed=jnp.ones((), bool))
    tipped = _placed(env, lamp_tilt=0.6)
    assert not ok(tipped) and bool(env.failed(tipped, info)) and not bool(env.failed(_placed(env), info))


# -- episodes --------------------------------------------------------------------------
def test_half_the_tolerance_seats_the_cap(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    m = out["metrics"]
    assert np.all(m["lateral"] <= env.tolerance_m) and np.all(m["depth"] >= ale.DEPTH_OK)
    assert np.all(m["lamp_upright"] > 0.999)


def test_twice_the_tolerance_jams_on_the_collar(env):
    """The jam ends the episode with the skirt pressed on the collar's edge (a free cap there tips
    off the collar: the held one is the resting contact to check for penetration)."""
    tol = env.tolerance_m
    for s, T in env_cases.twice(NAME):
        m = jax.tree.map(float, s.metrics)
        assert m["jammed"] == 1 and m["failed"] == 1, m
        assert abs(m["depth"]) < 1e-3 and m["lateral"] > 1.5 * tol  # on the collar's edge
        assert T < env.max_decisions  # the jam ends the episode
        c = s.data._impl.contact
        body = env.mj_model.geom_bodyid[np.asarray(c.geom)]
        dist = np.asarray(c.dist)[np.all(np.sort(body, axis=1) == sorted((env.lamp_b, env.cap_b)), axis=1)]
        assert dist.size and -dist.min() < 0.2 * tol  # pressed, not sunk in


def test_keyboard_operator_rescues_a_jamming_policy(env):
    """Two episodes: in one (seed 1) the operator hands back once the cap is over the collar and the
    policy seats it; in the other it is still in control when the cap seats (both succeed:
    test_envs_tasks.py)."""
    handed_back = []
    for seed in range(2):
        s, T, rec, op = env_cases.rescue(NAME, seed, seed)
        assert float(s.metrics["jammed"]) == 0
        iv = np.array([r["intervened"] for r in rec])
        assert np.argmax(iv) > 10  # nothing to correct while fetching the cap
        handed_back.append(bool(np.sum(iv[:-1] & ~iv[1:])))
    assert handed_back[1]
