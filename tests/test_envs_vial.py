"""Vial transfer: what is special to it (tests/test_envs_tasks.py checks what every task must do, on
the same env and episodes, tests/env_cases.py): its constants and reset ranges, contact
penetration seated, the success predicate, how 0.5x and 2x the tolerance end (2x jams on the rim),
pressing too hard breaks the vial, the keyboard operator's increments.

One compiled reset/execute serves every episode here (expert parameters are array leaves, the
operator drives the same env); episodes are capped at 110 decisions (the expert needs 60-100 for
both vials; a jam or a break ends an episode after 30-60).
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import vial_transfer as vt
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "vial_transfer"
CAP = env_cases.CASES[NAME].cap  # the task contract's env (one compile)


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


@pytest.fixture(scope="module")
def run(env):
    def go(seed=0, n=1, **kw):
        out = envs.rollout(env, envs.scripted_expert(NAME, env=env, **kw), jax.random.key(seed), num_envs=n)
        return jax.tree.map(np.asarray, out)

    return go


def test_constants_and_reset_ranges(env):
    assert NAME in envs.TASKS and NAME not in envs.PLANNED
    assert vt.ENV.default_config().max_decisions == 250 and env.max_decisions == CAP and env.platform == "fr3_pgi"
    assert env.tolerance_m == 3.5e-4 and env.variation_m == (0.4, 0.4) and env.instruction
    assert env.state_size == 19 and env.action_size == 7 and env.substeps == 33
    assert env.operator_interface == "keyboard"
    with pytest.raises(TypeError):
        envs.scripted_expert(NAME, env=env, crush_z=0.03)
    # resets (the compiled reset the episodes below use): racks apart within the region, vials
    # upright on the table in the source rack, the arm within 3 cm of its start pose
    c, half = np.asarray(vt.REGION_CENTER), np.asarray(env.variation_m) / 2
    start = env._home_tcp[0][0] + env.start_tcp_offset()[0]
    for k in jax.random.split(jax.random.key(2), 3):
        s = env.jit_reset(k)
        q = np.asarray(s.data.qpos)
        rack, src = q[env.rack_q : env.rack_q + 2], np.asarray(s.info["source"][:2])
        assert np.all(np.abs(rack - c) <= half + 1e-6) and np.all(np.abs(src - c) <= half + 1e-6)
        assert np.linalg.norm(rack - src) > 0.12
        for vq in env.vial_q:
            assert abs(q[vq + 2] - env.table_z) < 1e-6
            assert np.linalg.norm(q[vq : vq + 2] - src) == pytest.approx(vt.PITCH / np.sqrt(2), abs=1e-6)
        assert np.all(np.abs(np.asarray(s.data.site_xpos[env.slots[0].tcp]) - start) < 0.03 + 2e-3)
        assert float(s.success) == 0 and float(s.done) == 0


# -- C MuJoCo on the env's own model -------------------------------------------------
def _settle(env, vial_xyz, seconds, push=0.0):
    """Arm held by gravity compensation, rack on the table; max contact penetration after 0.2 s."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.rack_q : env.rack_q + 7] = [0.1, 0.15, env.table_z, 1, 0, 0, 0]
    d.qpos[env.vial_q[0] : env.vial_q[0] + 7] = [*vial_xyz, 1, 0, 0, 0]
    d.qpos[env.vial_q[1] : env.vial_q[1] + 7] = [-0.1, 0.1, env.table_z, 1, 0, 0, 0]

    def press(i, d):
        d.xfrc_applied[env.vial_b[0], 2] = -push

    return settle(env, m, d, seconds, press), d


def test_resting_penetration_well_below_tolerance(env):
    x, y = np.array([0.1, 0.15]) + vt.SLOTS[0]
    seated = (x, y, env.table_z + vt.PLATE_H + 2e-5)
    pen_rest, d = _settle(env, seated, 0.6)
    assert d.ncon > 0 and pen_rest < 0.05 * env.tolerance_m
    assert abs(d.qpos[env.rack_q + 2] - env.table_z) < 2e-5  # rack on the table, not sunk
    pen_push, _ = _settle(env, seated, 0.4, push=10.0)  # pressed onto the floor with 10 N
    assert pen_push < 0.2 * env.tolerance_m
    pen_table, d = _settle(env, (-0.1, 0.2, env.table_z), 0.6)  # standing on the table
    assert pen_table < 0.05 * env.tolerance_m
    assert abs(d.qpos[env.vial_q[0] + 2] - env.table_z) < 2e-5 and d.xmat[env.vial_b[0]][8] > 0.9999


# -- the success predicate, on hand-placed states -------------------------------------
def _placed(env, offsets=((0, 0, 0), (0, 0, 0)), tilt=0.0):
    """Host data with both vials in their sockets (offset in the rack frame, m) and vial A tilted."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.rack_q : env.rack_q + 7] = [0.05, 0.2, env.table_z, np.cos(0.3), 0, 0, np.sin(0.3)]
    mujoco.mj_kinematics(m, d)
    Rr = d.xmat[env.rack_b].reshape(3, 3)
    for i, vq in enumerate(env.vial_q):
        p = d.xpos[env.rack_b] + Rr @ (np.array([*vt.SLOTS[i], vt.PLATE_H]) + offsets[i])
        q = [np.cos(tilt / 2), np.sin(tilt / 2), 0, 0] if i == 0 else [1, 0, 0, 0]
        d.qpos[vq : vq + 7] = [*p, *q]
    mujoco.mj_kinematics(m, d)
    return SimpleNamespace(
        site_xpos=d.site_xpos.copy(),
        site_xmat=d.site_xmat.reshape(-1, 3, 3).copy(),
        xmat=d.xmat.reshape(-1, 3, 3).copy(),
        ten_length=d.ten_length.copy(),
    )


def test_success_is_geometric_for_both_vials(env):
    info = {"broken": jnp.zeros((), bool), "jammed": jnp.zeros((), bool)}

    def ok(d, **kw):
        return bool(env.success(d, {**info, **kw}))

    tol = env.tolerance_m
    assert ok(_placed(env))
    assert ok(_placed(env, ((0.8 * tol, 0, 0), (0, -0.8 * tol, 0))))
    assert not ok(_placed(env, ((1.2 * tol, 0, 0), (0, 0, 0))))  # vial A off its socket axis
    assert not ok(_placed(env, ((0, 0, 0), (0, 1.2 * tol, 0))))  # vial B
    assert not ok(_placed(env, ((0, 0, 0), (0, 0, vt.SOCKET_H - vt.DEPTH_OK + 1e-3))))  # B not deep enough
    assert not ok(_placed(env, tilt=0.6))  # A tipped in its socket
    assert not ok(_placed(env), broken=jnp.ones((), bool))
    assert not ok(_placed(env), jammed=jnp.ones((), bool))
    assert bool(env.failed(_placed(env, tilt=0.6), {**info})) and not bool(env.failed(_placed(env), info))


# -- episodes --------------------------------------------------------------------------
def test_half_the_tolerance_seats_both(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    m = out["metrics"]
    assert m["lateral_a"][0] <= env.tolerance_m and m["lateral_b"][0] <= env.tolerance_m
    assert m["depth_a"][0] >= vt.DEPTH_OK and m["depth_b"][0] >= vt.DEPTH_OK
    assert m["rim_steps"][0] < vt.JAM_STEPS and m["broken"][0] == 0


def test_twice_the_tolerance_jams_on_the_rim(env):
    for s, T in env_cases.twice(NAME):
        m = jax.tree.map(float, s.metrics)
        assert m["jammed"] == 1 and m["failed"] == 1
        assert abs(m["depth_a"]) < 1e-3 and m["placed"] == 0  # standing on the rim
        assert m["lateral_a"] > 1.5 * env.tolerance_m
        assert T < env.max_decisions  # the jam ends the episode


def test_pressing_too_hard_breaks_the_vial(env, run):
    out = run(seed=0, lateral_error_m=0.5 * env.tolerance_m, insert_step_m=0.008)
    m = out["metrics"]
    assert out["success"][0] == 0.0 and m["broken"][0] == 1 and m["failed"][0] == 1
    assert m["placed"][0] == 0


def test_keyboard_operator_rescues_a_jamming_policy_in_increments(env):
    s, T, rec, op = env_cases.rescue(NAME, 0, 0)  # succeeds and hands back: test_envs_tasks.py
    assert float(s.metrics["jammed"]) == 0
    iv = np.array([r["intervened"] for r in rec])
    assert np.argmax(iv) > 10  # nothing to correct while fetching vial A
    assert np.sum(iv[:-1] & ~iv[1:]) >= 1  # control handed back after vial A
    kb = op.keyboard
    Rb = np.asarray(op._bases(s))[0]
    for r in rec:
        if not r["intervened"]:
            continue
        mag = np.abs(r["executed"][:, :3] @ Rb.T)  # keyboard increments on task-frame axes
        assert (
            np.isclose(mag, 0, atol=1e-6)
            | np.isclose(mag, kb.fine_m, atol=1e-6)
            | np.isclose(mag, kb.coarse_m, atol=1e-6)
        ).all()
