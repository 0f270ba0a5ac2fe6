"""Pipette tip attachment: what is special to it (tests/test_envs_tasks.py checks what every task must
do, on the same env and episodes, tests/env_cases.py): its constants and reset ranges, contact
penetration, the success predicate, how 0.5x and 2x the tolerance end (2x stands on the rim; rammed onto it, it jams),
pressing too hard crushes the tip, the operator hands back with the nozzle in the bore.

One env config (the task's defaults) and one compiled reset/step serve every episode here (expert
parameters are array leaves, the operator drives the same env). The expert attaches in about 15
decisions; a jam or a crush ends an episode within about 25.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import pipette_tip_attachment as pta
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "pipette_tip_attachment"
N = 2


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


@pytest.fixture(scope="module")
def run(env):
    def go(seed=0, n=N, **kw):
        out = envs.rollout(env, envs.scripted_expert(NAME, env=env, **kw), jax.random.key(seed), num_envs=n)
        return jax.tree.map(np.asarray, out)

    return go


def test_constants_and_reset_ranges(env):
    assert NAME in envs.TASKS and env.platform == "ur5e_pgi" and env.instruction
    assert env.max_decisions == 90 and env.tolerance_m == 2.5e-4
    assert env.state_size == 19 and env.action_size == 7 and env.substeps == 33
    # resets: the box within its square and yaw range, the target tip in one of its 15 holes (the
    # hole varies), the pipette where the weld holds it (nozzle 70 mm below the TCP), jaws closed
    c, half = np.asarray(pta.REGION_CENTER), np.asarray(env.variation_m) / 2
    seen = set()
    for k in jax.random.split(jax.random.key(2), 6):
        s = env.jit_reset(k)
        box, tip = np.asarray(s.info["box_pose"]), np.asarray(s.info["tip_pose"])
        assert np.all(np.abs(box[:2] - c) <= half + 1e-6)
        yaw = 2 * np.arctan2(box[6], box[3])
        assert abs(yaw) <= pta.YAW_MAX + 1e-6
        R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        hole = int(s.info["hole"])
        np.testing.assert_allclose(tip[:2], box[:2] + R @ pta.holes()[hole], atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(s.data.site_xpos[env.rim_site]),
            [tip[0], tip[1], env.table_z + pta.PLATE_Z + pta.RIM_Z],
            atol=1e-6,
        )
        seen.add(hole)
        tcp = np.asarray(s.data.site_xpos[env.slots[0].tcp])
        np.testing.assert_allclose(np.asarray(s.data.site_xpos[env.nozzle_site]), tcp - [0, 0, pta.NOZ_Z], atol=5e-4)
        assert float(env.ee_state(s.data, env.slots[0])[0]) > 0.8
        assert float(s.success) == 0 and float(s.done) == 0
    assert len(seen) >= 3


# -- C MuJoCo on the env's own model -------------------------------------------------
def _settle(env, offset_xy, push, seconds=0.5):
    """The arm floating under gravity compensation, the tip placed under the nozzle (offset laterally
    in the tip frame) and the pipette pushed down with ``push`` N; max contact penetration."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.jaw_q] = pta.R_HANDLE
    mujoco.mj_kinematics(m, d)
    pos, quat = env._pipette_in_housing()
    Rh = d.xmat[env.housing_b].reshape(3, 3)
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, d.xquat[env.housing_b], quat)
    d.qpos[env.pipette_q : env.pipette_q + 7] = [*(d.xpos[env.housing_b] + Rh @ pos), *q]
    mujoco.mj_kinematics(m, d)
    nozzle = d.site_xpos[env.nozzle_site].copy()
    floor = pta.FLOOR_Z if offset_xy is None else pta.RIM_Z  # seated on the floor, or on the rim
    off = np.zeros(2) if offset_xy is None else np.asarray(offset_xy)
    d.mocap_pos[env.tip_mocap] = [nozzle[0] - off[0], nozzle[1] - off[1], nozzle[2] - floor + 1e-5]
    d.mocap_quat[env.tip_mocap] = [1, 0, 0, 0]

    def press(i, d):  # ramped in over 0.1 s: a push, not a drop
        d.xfrc_applied[env.pipette_b, 2] = -push * min(1.0, i * m.opt.timestep / 0.1)

    pen = settle(env, m, d, seconds, press)
    mujoco.mj_kinematics(m, d)
    return pen, d, np.asarray(d.site_xpos[env.nozzle_site]) - d.mocap_pos[env.tip_mocap]


def test_resting_penetration_well_below_tolerance(env):
    tol = env.tolerance_m
    pen, d, rel = _settle(env, None, push=0.0)
    assert d.ncon > 0 and pen < 0.05 * tol
    pen, d, rel = _settle(env, None, push=10.0)  # pressed onto the bore floor with 10 N
    assert pen < 0.2 * tol and rel[2] > pta.FLOOR_Z - 0.2 * tol
    pen, d, rel = _settle(env, (2 * tol, 0.0), push=10.0)  # 2x off: stands on the rim, pressed
    assert pen < 0.2 * tol and rel[2] > pta.RIM_Z - 0.2 * tol


# -- the success predicate, on hand-placed states -------------------------------------
def _placed(env, offset=(0.0, 0.0, 0.0), yaw=0.4):
    """Host data with the nozzle at ``offset`` (tip frame, m) from the bore floor's centre."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.mocap_pos[env.tip_mocap] = [0.02, 0.15, env.table_z + pta.PLATE_Z]
    d.mocap_quat[env.tip_mocap] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    p = d.mocap_pos[env.tip_mocap] + R @ (np.array([0, 0, pta.FLOOR_Z]) + offset)
    d.qpos[env.pipette_q : env.pipette_q + 7] = [*p, 1, 0, 0, 0]
    mujoco.mj_kinematics(m, d)
    return SimpleNamespace(
        site_xpos=d.site_xpos.copy(),
        site_xmat=d.site_xmat.reshape(-1, 3, 3).copy(),
        xmat=d.xmat.reshape(-1, 3, 3).copy(),
    )


def test_success_is_geometric(env):
    info = {"attached": jnp.ones((), bool), "crushed": jnp.zeros((), bool), "jammed": jnp.zeros((), bool)}

    def ok(d, **kw):
        return bool(env.success(d, {**info, **kw}))

    tol = env.tolerance_m
    assert ok(_placed(env)) and ok(_placed(env, (0.0, -0.8 * tol, 0.0)))
    assert not ok(_placed(env, (1.2 * tol, 0.0, 0.0)))  # off the tip axis
    assert not ok(_placed(env, (0.0, 0.0, pta.BORE_DEPTH - pta.DEPTH_OK + 5e-4)))  # not deep enough
    assert not ok(_placed(env), attached=jnp.zeros((), bool))  # not pressed on
    assert not ok(_placed(env), crushed=jnp.ones((), bool))
    assert not ok(_placed(env), jammed=jnp.ones((), bool))
    assert bool(env.failed(_placed(env), {**info, "crushed": jnp.ones((), bool)}))
    assert not bool(env.failed(_placed(env), info))


# -- episodes --------------------------------------------------------------------------
def test_half_the_tolerance_attaches(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    m = out["metrics"]
    assert np.all(m["lateral"] <= env.tolerance_m) and np.all(m["depth"] >= pta.DEPTH_OK)
    assert np.all(m["peak_force"] >= pta.F_ATTACH) and np.all(m["peak_force"] <= pta.F_CRUSH)
    assert np.all(out["decision_steps"] < 30)


def test_twice_the_tolerance_stands_on_the_rim(env):
    for s, _ in env_cases.twice(NAME):  # entering at 0.5 mm a step, it stands on the rim: no tip
        m = jax.tree.map(float, s.metrics)
        assert m["attached"] == 0 and m["jammed"] == 0 and float(s.success) == 0
        assert abs(m["depth"]) < 1e-3 and m["lateral"] > 1.5 * env.tolerance_m  # on the rim


def test_ramming_the_rim_jams(env, run):
    """Twice the tolerance entered at 1.5 mm a step (the expert's speed before issue 31): pressed onto
    the rim for 6 control steps, the tip jams and the episode ends."""
    out = run(seed=0, n=2, lateral_error_m=2.0 * env.tolerance_m, entry_step_m=0.0015)
    m = out["metrics"]
    assert np.all(m["jammed"] == 1) and np.all(m["failed"] == 1) and np.all(m["attached"] == 0)
    assert np.all(np.abs(m["depth"]) < 1e-3) and np.all(out["decision_steps"] < env.max_decisions)


def test_pressing_too_hard_crushes_the_tip(env, run):
    out = run(seed=1, n=1, lateral_error_m=0.5 * env.tolerance_m, press_step_m=0.01)
    m = out["metrics"]
    assert out["success"][0] == 0.0 and m["crushed"][0] == 1 and m["failed"][0] == 1
    assert m["peak_force"][0] > pta.F_CRUSH


def test_keyboard_operator_hands_back_with_the_nozzle_in_the_bore(env):
    s, T, rec, op = env_cases.rescue(NAME, 0, 0)  # succeeds: test_envs_tasks.py
    assert op.interface == "keyboard" and float(s.metrics["jammed"]) == 0
    iv = np.array([r["intervened"] for r in rec])
    assert np.argmax(iv) > 3  # nothing to correct while moving over the box
    assert not iv[-1]  # handed back once the nozzle is in the bore: the policy presses the tip on
