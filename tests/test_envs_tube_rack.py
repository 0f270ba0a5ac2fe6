"""Tube rack loading: what is special to it (tests/test_envs_tasks.py checks what every task must do,
on the same env and episodes, tests/env_cases.py): its constants and reset ranges, contact
penetration, the slot's lateral and angular clearance in C MuJoCo, the success predicate (lateral,
yaw, seated, let go), how 0.5x (both axes) and 2x the angular tolerance end (2x jams on the rim),
the operator turns the rack back within the tolerance.

One env config and one compiled reset/step serve every episode here (expert parameters are array
leaves, the operator drives the same env). The expert loads the rack in about 35 decisions.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import tube_rack_loading as trl
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "tube_rack_loading"


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


def _yaw(q):
    return 2 * np.arctan2(q[3], q[0])


def test_constants_and_reset_ranges(env):
    assert NAME in envs.TASKS and env.platform == "fr3_pgi" and env.instruction
    assert (
        env.max_decisions == 150 and env.tolerance_m == 2.5e-4 and env.tolerance_rad == pytest.approx(np.deg2rad(0.3))
    )
    assert env.variation_m == (0.4, 0.4) and env.state_size == 19 and env.action_size == 7
    c, half = np.asarray(trl.REGION_CENTER), np.asarray(env.variation_m) / 2
    for k in jax.random.split(jax.random.key(2), 3):
        s = env.jit_reset(k)
        q = np.asarray(s.data.qpos)[env.rack_q : env.rack_q + 7]
        lp = np.asarray(s.data.mocap_pos)[env.loader_mocap]
        lq = np.asarray(s.data.mocap_quat)[env.loader_mocap]
        assert np.all(np.abs(q[:2] - c) <= half + 1e-6) and np.all(np.abs(lp[:2] - c) <= half + 1e-6)
        assert np.linalg.norm(q[:2] - lp[:2]) > 0.15 and abs(q[2] - env.table_z) < 1e-6
        h = env.home_heading
        assert abs(_yaw(q[3:]) - h) <= trl.RACK_YAW + 1e-5 and abs(_yaw(lq) - h) <= trl.LOADER_YAW + 1e-5
        np.testing.assert_allclose(np.asarray(s.info["loader_pose"]), [*lp, *lq], atol=1e-6)
        assert float(s.success) == 0 and float(s.done) == 0


# -- C MuJoCo on the env's own model -------------------------------------------------
def _model_at(env, rack_xyz, yaw=0.0):
    """Host data: loader at (0.1, 0.3) square to the world, the rack placed at ``rack_xyz`` turned by ``yaw``."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.mocap_pos[env.loader_mocap] = [0.1, 0.3, env.table_z]
    d.mocap_quat[env.loader_mocap] = [1, 0, 0, 0]
    d.qpos[env.rack_q : env.rack_q + 7] = [*rack_xyz, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    return m, d


def test_resting_penetration_well_below_tolerance(env):
    tol = env.tolerance_m
    floor = env.table_z + trl.BASE_H
    for xyz, push in (
        ((0.1, 0.3, floor + 2e-5), 0.0),
        ((0.1, 0.3, floor + 2e-5), 10.0),
        ((-0.1, 0.15, env.table_z), 0.0),
    ):
        m, d = _model_at(env, xyz)

        def press(i, d, push=push, dt=m.opt.timestep):
            d.xfrc_applied[env.rack_b, 2] = -push * min(1.0, i * dt / 0.1)

        pen = settle(env, m, d, 0.5, press)
        assert d.ncon > 0 and pen < (0.2 if push else 0.05) * tol
        assert d.xmat[env.rack_b][8] > 0.9999


def _wall_contacts(env, dx=0.0, dy=0.0, yaw=0.0, dz=0.0):
    """(normal z, penetration) of each contact between the rack's edge and the slot's walls, the rack
    shifted by (dx, dy) and turned by ``yaw`` from the slot's axis, its bottom ``dz`` above the rim."""
    m, d = _model_at(env, (0.1 + dx, 0.3 + dy, env.table_z + trl.BASE_H + trl.WALL_H + dz), yaw)
    mujoco.mj_forward(m, d)
    out = [(abs(c.frame[2]), -c.dist) for c in d.contact[: d.ncon] if sorted(env.geom_role[c.geom]) == [1, 2]]
    return np.array(out).reshape(-1, 2)


def test_the_slot_takes_half_the_tolerance_and_stops_twice_it(env):
    tol, tol_r = env.tolerance_m, env.tolerance_rad
    for dx, dy, yaw in [(0.0, 0.5 * tol, 0.5 * tol_r), (0.5 * tol, 0.0, -0.5 * tol_r), (0.0, -0.5 * tol, -0.5 * tol_r)]:
        for dz in (-2e-5, -0.006):
            assert len(_wall_contacts(env, dx, dy, yaw, dz)) == 0, (dx, dy, yaw, dz)
    # the play is the lateral tolerance: 0.9x goes in square to the slot, 0.8x of the angular one on the axis
    for dx, dy, yaw in [(0.9 * tol, 0.0, 0.0), (0.0, -0.9 * tol, 0.0), (0.0, 0.0, 0.8 * tol_r)]:
        assert len(_wall_contacts(env, dx, dy, yaw, -2e-5)) == 0, (dx, dy, yaw)
    # just beyond it on either axis the edge meets the rim's corner (1.1x: 0.275 mm; 1.4x: 0.29 mm at the ends)
    for dx, dy, yaw in [(1.1 * tol, 0.0, 0.0), (0.0, -1.1 * tol, 0.0), (0.0, 0.0, 1.4 * tol_r)]:
        rim = _wall_contacts(env, dx, dy, yaw, -2e-5)
        assert len(rim) and np.all(rim[:, 0] > 0.7), (dx, dy, yaw)
    twice = [(2 * tol, 0.0, 0.0), (0.0, 2 * tol, 0.0), (0.0, 0.0, 2 * tol_r), (0.0, 0.0, -2 * tol_r)]
    for dx, dy, yaw in [(1.2 * tol, 0.0, 0.0), (0.0, 0.0, 1.6 * tol_r)] + twice:
        rim = _wall_contacts(env, dx, dy, yaw, -2e-5)
        assert len(rim) and np.any(rim[:, 0] > 0.99), (dx, dy, yaw)  # the corners stand on the rim
        assert _wall_contacts(env, dx, dy, yaw, -0.006)[:, 1].max() > 0.5 * trl.RHO


# -- the success predicate, on hand-placed states -------------------------------------
def _placed(env, offset=(0.0, 0.0, 0.0), yaw=0.0, tilt=0.0):
    """Host kinematics: the rack seated in a loader turned by 0.4 rad, offset in the loader frame."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    ly = 0.4
    d.mocap_pos[env.loader_mocap] = [0.05, 0.25, env.table_z]
    d.mocap_quat[env.loader_mocap] = [np.cos(ly / 2), 0, 0, np.sin(ly / 2)]
    Rl = np.array([[np.cos(ly), -np.sin(ly), 0], [np.sin(ly), np.cos(ly), 0], [0, 0, 1]])
    p = np.array([0.05, 0.25, env.table_z]) + Rl @ (np.array([0.0, 0.0, trl.BASE_H]) + offset)
    q = np.array([np.cos((ly + yaw) / 2), 0, 0, np.sin((ly + yaw) / 2)])
    if tilt:
        mujoco.mju_mulQuat(q, q, np.array([np.cos(tilt / 2), np.sin(tilt / 2), 0, 0]))
    d.qpos[env.rack_q : env.rack_q + 7] = [*p, *q]
    mujoco.mj_kinematics(m, d)
    return SimpleNamespace(
        site_xpos=d.site_xpos.copy(),
        site_xmat=d.site_xmat.reshape(-1, 3, 3).copy(),
        xmat=d.xmat.reshape(-1, 3, 3).copy(),
        ten_length=d.ten_length.copy(),
    )


def test_success_is_geometric_in_position_and_yaw(env):
    info = {"jammed": jnp.zeros((), bool), "damaged": jnp.zeros((), bool)}

    def ok(d, **kw):
        return bool(env.success(d, {**info, **kw}))

    tol, tol_r = env.tolerance_m, env.tolerance_rad
    assert ok(_placed(env)) and ok(_placed(env, yaw=0.8 * tol_r)) and ok(_placed(env, yaw=np.pi - 0.8 * tol_r))
    assert ok(_placed(env, (0.8 * tol, 0.0, 0.0))) and ok(_placed(env, (0.0, -0.8 * tol, 0.0)))
    assert not ok(_placed(env, yaw=1.2 * tol_r)) and not ok(_placed(env, yaw=-1.2 * tol_r))
    assert not ok(_placed(env, (0.0, 1.2 * tol, 0.0)))
    assert not ok(_placed(env, (0.0, 0.0, trl.WALL_H - trl.DEPTH_OK + 1e-3)))  # not seated
    assert not ok(_placed(env, tilt=np.deg2rad(2.0)))
    assert not ok(_placed(env), jammed=jnp.ones((), bool)) and not ok(_placed(env), damaged=jnp.ones((), bool))
    assert bool(env.failed(_placed(env, tilt=np.deg2rad(15.0)), info)) and not bool(env.failed(_placed(env), info))


# -- episodes --------------------------------------------------------------------------
def test_half_the_tolerance_loads_the_rack(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    m = out["metrics"]
    assert m["lateral"][0] <= env.tolerance_m and abs(m["yaw"][0]) <= env.tolerance_rad
    assert m["rim_steps"][0] < trl.JAM_STEPS and m["damaged"][0] == 0 and m["depth"][0] >= trl.DEPTH_OK


def test_twice_the_angular_tolerance_jams_on_the_rim(env):
    for s, T in env_cases.twice(NAME):
        m = jax.tree.map(float, s.metrics)
        assert m["jammed"] == 1 and m["failed"] == 1
        assert abs(m["depth"]) < 1e-3 and abs(m["yaw"]) > 1.5 * env.tolerance_rad
        assert m["lateral"] < env.tolerance_m and T < env.max_decisions


def test_keyboard_operator_turns_the_rack_back_within_the_tolerance(env):
    s, T, rec, op = env_cases.rescue(NAME, 0, 0)  # succeeds and hands back: test_envs_tasks.py
    m = jax.tree.map(float, s.metrics)
    assert m["jammed"] == 0 and abs(m["yaw"]) <= env.tolerance_rad, m
    iv = np.array([r["intervened"] for r in rec])
    assert np.argmax(iv) > 5  # nothing to correct while fetching the rack
    assert np.sum(iv[:-1] & ~iv[1:]) >= 1  # control handed back once the rack is in
