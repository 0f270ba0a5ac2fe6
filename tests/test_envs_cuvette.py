"""Cuvette transfer: what is special to it (tests/test_envs_tasks.py checks what every task must do,
on the same env and episodes, tests/env_cases.py): its constants and reset ranges, contact
penetration, the square socket's lateral and angular clearance in C MuJoCo, the success predicate
(lateral and yaw), how 0.5x (both axes) and 2x the angular tolerance end (2x jams on the rim),
pressing too hard breaks a cuvette, the keyboard operator turns it back in increments.

One env config and one compiled reset/step serve every episode here (expert parameters are array
leaves, the operator drives the same env); episodes are capped at CAP decisions.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import cuvette_transfer as ct
from envs import vial_transfer as vt
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "cuvette_transfer"
CAP = 130


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


@pytest.fixture(scope="module")
def run(env):
    def go(seed=0, n=1, **kw):
        out = envs.rollout(env, envs.scripted_expert(NAME, env=env, **kw), jax.random.key(seed), num_envs=n)
        return jax.tree.map(np.asarray, out)

    return go


def _heading(q):
    return 2 * np.arctan2(q[3], q[0])  # yaw of a z-rotation quaternion


def test_constants_and_reset_ranges(env):
    assert NAME in envs.TASKS and env.platform == "fr3_pgi" and env.instruction
    assert ct.ENV.default_config().max_decisions == 260 and env.max_decisions == CAP
    assert env.tolerance_m == 3e-4 and env.tolerance_rad == pytest.approx(np.deg2rad(2.0))
    assert env.variation_m == (0.25, 0.25) and env.state_size == 19 and env.action_size == 7
    c, half = np.asarray(vt.REGION_CENTER), np.asarray(env.variation_m) / 2
    for k in jax.random.split(jax.random.key(2), 3):
        s = env.jit_reset(k)
        q = np.asarray(s.data.qpos)
        rack, src = q[env.rack_q : env.rack_q + 2], np.asarray(s.info["source"][:2])
        assert np.all(np.abs(rack - c) <= half + 1e-6) and np.all(np.abs(src - c) <= half + 1e-6)
        assert np.linalg.norm(rack - src) > 0.09
        for vq in env.vial_q:  # upright on the table, square to the source rack within 2 deg
            assert abs(q[vq + 2] - env.table_z) < 1e-6
            turn = (_heading(q[vq + 3 : vq + 7]) - float(s.info["source"][2]) + np.pi / 4) % (np.pi / 2) - np.pi / 4
            assert abs(turn) <= np.deg2rad(2.0) + 1e-5
        assert float(s.success) == 0 and float(s.done) == 0


# -- C MuJoCo on the env's own model -------------------------------------------------
def _settle(env, xyz, yaw=0.0, seconds=0.5, push=0.0):
    """Rack at (0.1, 0.15), square to the world; cuvette A placed at ``xyz`` turned by ``yaw``; pushed
    down with ``push`` N (ramped in over 0.1 s); max penetration after 0.2 s."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.rack_q : env.rack_q + 7] = [0.1, 0.15, env.table_z, 1, 0, 0, 0]
    d.qpos[env.vial_q[0] : env.vial_q[0] + 7] = [*xyz, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    d.qpos[env.vial_q[1] : env.vial_q[1] + 7] = [-0.1, 0.1, env.table_z, 1, 0, 0, 0]

    def press(i, d):
        d.xfrc_applied[env.vial_b[0], 2] = -push * min(1.0, i * m.opt.timestep / 0.1)

    return settle(env, m, d, seconds, press), d


def test_resting_penetration_well_below_tolerance(env):
    tol = env.tolerance_m
    x, y = np.array([0.1, 0.15]) + vt.SLOTS[0]
    pen, d = _settle(env, (x, y, env.table_z + vt.PLATE_H + 2e-5))
    assert d.ncon > 0 and pen < 0.05 * tol
    assert abs(d.qpos[env.rack_q + 2] - env.table_z) < 2e-5  # the rack on the table, not sunk
    pen, _ = _settle(env, (x, y, env.table_z + vt.PLATE_H + 2e-5), push=10.0)
    assert pen < 0.2 * tol
    pen, d = _settle(env, (-0.1, 0.2, env.table_z))  # on the table
    assert pen < 0.05 * tol and d.xmat[env.vial_b[0]][8] > 0.9999


def _wall_contacts(env, dx=0.0, dy=0.0, yaw=0.0, dz=0.0):
    """Cuvette A turned by ``yaw`` and shifted by (dx, dy) from its socket's axis (rack square to the
    world), its bottom ``dz`` above the rim; returns (normal z, penetration) of each contact
    between its edge spheres and its socket's walls, after one forward pass."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.rack_q : env.rack_q + 7] = [0.1, 0.15, env.table_z, 1, 0, 0, 0]
    x, y = np.array([0.1, 0.15]) + vt.SLOTS[0]
    z = env.table_z + vt.PLATE_H + ct.SOCKET_H + dz
    d.qpos[env.vial_q[0] : env.vial_q[0] + 7] = [x + dx, y + dy, z, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    d.qpos[env.vial_q[1] : env.vial_q[1] + 7] = [-0.1, 0.1, env.table_z, 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    role = env.geom_role
    out = [(abs(c.frame[2]), -c.dist) for c in d.contact[: d.ncon] if sorted(role[c.geom]) == [1, 3]]
    return np.array(out).reshape(-1, 2)


def test_the_square_socket_takes_half_the_tolerance_and_stops_twice_it(env):
    """Within 0.5x on both axes (any direction) the cuvette's edge clears the walls all the way
    down; just beyond the lateral tolerance it meets the rim; from 1.2x (and at 2x on either axis)
    its edge spheres stand on the wall tops (vertical normals: the jam rule's contacts) and would
    cut into the walls further down."""
    tol, tol_r = env.tolerance_m, env.tolerance_rad
    half = [
        (0.5 * tol, 0.0, 0.5 * tol_r),
        (0.0, -0.5 * tol, -0.5 * tol_r),
        (0.5 * tol / np.sqrt(2), 0.5 * tol / np.sqrt(2), 0.5 * tol_r),
    ]
    for dx, dy, yaw in half:
        for dz in (-2e-5, -0.006):  # at the rim, and halfway down
            assert len(_wall_contacts(env, dx, dy, yaw, dz)) == 0, (dx, dy, yaw, dz)
    # the play is the lateral tolerance: 0.9x goes in square to the socket, 1.1x meets the rim's corner
    for dx, dy, yaw in [(0.9 * tol, 0.0, 0.0), (0.0, -0.9 * tol, 0.0), (0.0, 0.0, 1.4 * tol_r)]:
        assert len(_wall_contacts(env, dx, dy, yaw, -2e-5)) == 0, (dx, dy, yaw)
    for dx, dy, yaw in [(1.1 * tol, 0.0, 0.0), (0.0, -1.1 * tol, 0.0), (0.0, 0.0, 1.6 * tol_r)]:
        rim = _wall_contacts(env, dx, dy, yaw, -2e-5)
        assert len(rim) and np.all(rim[:, 0] > 0.7), (dx, dy, yaw)
    twice = [(2 * tol, 0.0, 0.0), (0.0, 2 * tol, 0.0), (0.0, 0.0, 2 * tol_r), (0.0, 0.0, -2 * tol_r)]
    for dx, dy, yaw in [(1.2 * tol, 0.0, 0.0), (0.0, 0.0, 1.8 * tol_r)] + twice:
        rim = _wall_contacts(env, dx, dy, yaw, -2e-5)
        assert len(rim) and np.all(rim[:, 0] > 0.99), (dx, dy, yaw)
        assert _wall_contacts(env, dx, dy, yaw, -0.006)[:, 1].max() > 0.5 * ct.RHO


# -- the success predicate, on hand-placed states -------------------------------------
def _placed(env, offsets=((0, 0, 0), (0, 0, 0)), yaws=(0.0, 0.0), tilt=0.0, rack_yaw=0.6):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.rack_q : env.rack_q + 7] = [0.05, 0.2, env.table_z, np.cos(rack_yaw / 2), 0, 0, np.sin(rack_yaw / 2)]
    mujoco.mj_kinematics(m, d)
    Rr = d.xmat[env.rack_b].reshape(3, 3)
    for i, vq in enumerate(env.vial_q):
        p = d.xpos[env.rack_b] + Rr @ (np.array([*vt.SLOTS[i], vt.PLATE_H]) + offsets[i])
        a = rack_yaw + yaws[i]
        q = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])
        if i == 0 and tilt:
            mujoco.mju_mulQuat(q, q, np.array([np.cos(tilt / 2), np.sin(tilt / 2), 0, 0]))
        d.qpos[vq : vq + 7] = [*p, *q]
    mujoco.mj_kinematics(m, d)
    return SimpleNamespace(
        site_xpos=d.site_xpos.copy(),
        site_xmat=d.site_xmat.reshape(-1, 3, 3).copy(),
        xmat=d.xmat.reshape(-1, 3, 3).copy(),
        ten_length=d.ten_length.copy(),
    )


def test_success_is_geometric_in_position_and_yaw(env):
    info = {"broken": jnp.zeros((), bool), "jammed": jnp.zeros((), bool)}

    def ok(d, **kw):
        return bool(env.success(d, {**info, **kw}))

    tol, tol_r = env.tolerance_m, env.tolerance_rad
    assert ok(_placed(env)) and ok(_placed(env, yaws=(0.8 * tol_r, -0.8 * tol_r)))
    assert ok(_placed(env, yaws=(np.pi / 2 + 0.5 * tol_r, np.pi)))  # square: a quarter turn is the same
    assert ok(_placed(env, ((0.8 * tol, 0, 0), (0, -0.8 * tol, 0))))
    assert not ok(_placed(env, yaws=(1.2 * tol_r, 0.0)))  # cuvette A turned too far
    assert not ok(_placed(env, yaws=(0.0, np.pi / 2 - 1.2 * tol_r)))  # B
    assert not ok(_placed(env, ((1.2 * tol, 0, 0), (0, 0, 0))))
    assert not ok(_placed(env, ((0, 0, 0), (0, 0, ct.SOCKET_H - ct.DEPTH_OK + 1e-3))))
    assert not ok(_placed(env, tilt=0.6))
    assert not ok(_placed(env), broken=jnp.ones((), bool)) and not ok(_placed(env), jammed=jnp.ones((), bool))
    assert bool(env.failed(_placed(env, tilt=0.6), info)) and not bool(env.failed(_placed(env), info))


# -- episodes --------------------------------------------------------------------------
def test_half_the_tolerance_seats_both(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    m = out["metrics"]
    assert max(m["lateral_a"][0], m["lateral_b"][0]) <= env.tolerance_m
    assert max(abs(m["yaw_a"][0]), abs(m["yaw_b"][0])) <= env.tolerance_rad
    assert m["rim_steps"][0] < vt.JAM_STEPS and m["broken"][0] == 0


def test_twice_the_angular_tolerance_jams_on_the_rim(env):
    for s, T in env_cases.twice(NAME):
        m = jax.tree.map(float, s.metrics)
        assert m["jammed"] == 1 and m["failed"] == 1
        assert abs(m["depth_a"]) < 1e-3 and m["placed"] == 0  # standing on the rim
        assert abs(m["yaw_a"]) > 1.5 * env.tolerance_rad and m["lateral_a"] < env.tolerance_m
        assert T < env.max_decisions


def test_pressing_too_hard_breaks_the_cuvette(env, run):
    out = run(seed=1, insert_step_m=0.008)
    m = out["metrics"]
    assert out["success"][0] == 0.0 and m["broken"][0] == 1 and m["failed"][0] == 1 and m["placed"][0] == 0


def test_keyboard_operator_turns_it_back_in_increments(env):
    s, T, rec, op = env_cases.rescue(NAME, 0, 0)  # succeeds and hands back: test_envs_tasks.py
    m = jax.tree.map(float, s.metrics)
    assert m["jammed"] == 0 and max(abs(m["yaw_a"]), abs(m["yaw_b"])) <= env.tolerance_rad
    iv = np.array([r["intervened"] for r in rec])
    assert np.argmax(iv) > 10  # nothing to correct while fetching cuvette A
    assert np.sum(iv[:-1] & ~iv[1:]) >= 1  # control handed back after cuvette A
    kb = op.keyboard
    Rb = np.asarray(op._bases(s))[0]
    for r in rec:
        if r["intervened"]:  # keyboard increments on task-frame axes
            mag = np.abs(r["executed"][:, 3:6] @ Rb.T)
            assert (
                np.isclose(mag, 0, atol=1e-6)
                | np.isclose(mag, kb.fine_rad, atol=1e-6)
                | np.isclose(mag, kb.coarse_rad, atol=1e-6)
            ).all()
