"""Bulb dropper transfer: what is special to it (tests/test_envs_tasks.py checks what every task must
do, on the same env and episodes, tests/env_cases.py): its constants and hand, contact penetration,
the hand squeezes the bulb, how 0.5x and 2x the tolerance end, liquid failure modes, the master
arm's motion.

One compiled reset/execute serves every episode here (expert parameters are array leaves, the operator
drives the same env); episodes are capped at 60 decisions (the expert needs 25-50).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import bulb_dropper_transfer as bdt
from envs import liquid
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "bulb_dropper_transfer"
N = 1  # one episode per check: MJX physics on two CPU cores is most of the suite's time
CAP = 60


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


@pytest.fixture(scope="module")
def run(env):
    def go(seed=0, n=N, **kw):
        out = envs.rollout(env, envs.scripted_expert(NAME, env=env, **kw), jax.random.key(seed), num_envs=n)
        return jax.tree.map(np.asarray, out)

    return go


def test_constants_and_the_hand(env):
    assert NAME in envs.TASKS and NAME not in envs.PLANNED
    assert bdt.ENV.default_config().max_decisions == 150 and env.max_decisions == CAP and env.platform == "ur5e_l20"
    assert env.tolerance_m == 6e-3 and env.variation_m == (0.4, 0.2) and env.instruction
    # Eq. 21 with the L20's six hand commands in place of one gripper value
    assert env.slots[0].n_g == 6 and env.action_size == 12 and env.state_size == 24 and env.substeps == 33
    assert env.operator_interface == "master"
    with pytest.raises(TypeError):
        envs.scripted_expert(NAME, env=env, grasp_z=0.03)


# -- C MuJoCo on the env's own model ------------------------------------------------
def _data(env, thumb=bdt.HOLD[1], weld=True):
    """Arm at home, hand in the holding pose commanding the given thumb flexion, dropper where the weld holds it."""
    m = env.mj_model
    d = mujoco.MjData(m)
    s = env.slots[0]
    d.qpos[:] = env._home_q
    g = np.array(bdt.HOLD)
    g[1] = thumb
    d.qpos[s.ee_qadr] = np.array(bdt.HOLD) * s.ee_range
    for f in ("thumb", "index", "middle", "ring", "little"):
        d.qpos[env.hand_q[f"{f}_dist"]] = d.qpos[env.hand_q[f"{f}_flex"]]
    d.ctrl[s.ee_act] = s.ee_ctrl_offset + s.ee_ctrl_scale * g
    mujoco.mj_kinematics(m, d)
    pos, quat = env._dropper_in_palm()
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, d.xquat[env.palm_b], quat)
    d.qpos[env.dropper_q : env.dropper_q + 7] = [*(d.xpos[env.palm_b] + d.xmat[env.palm_b].reshape(3, 3) @ pos), *q]
    d.eq_active[env.weld] = weld
    mujoco.mj_forward(m, d)
    return d


def _settle(env, d, seconds, after=0.2):
    """Arm held (gravity compensation and joint PD); max penetration over contacts after ``after`` s."""
    s = env.slots[0]
    q0 = d.qpos[s.qadr].copy()

    def hold(i, d):  # joint PD on top of the gravity compensation
        d.qfrc_applied[s.dadr] += 400 * (q0 - d.qpos[s.qadr]) - 20 * d.qvel[s.dadr]

    return settle(env, env.mj_model, d, seconds, hold, after)


def test_resting_penetration_well_below_tolerance(env):
    tol, z_table, q = env.tolerance_m, env.table_z, env.dropper_q
    # dropper lying on the bench
    d = _data(env, weld=False)
    d.qpos[q : q + 7] = [0.1, 0.0, z_table + bdt.R_BARREL + 1e-4, np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]
    pen = _settle(env, d, 0.6)
    assert d.ncon > 0 and pen < 0.02 * tol
    assert abs(d.xpos[env.dropper_b][2] - (z_table + bdt.R_BARREL)) < 2e-4  # not sunk
    # dropper left standing in the flask, leaning on the neck
    d = _data(env, weld=False)
    d.qpos[env.flask_q : env.flask_q + 2] = [0.1, 0.15]
    d.qpos[q : q + 7] = [0.1, 0.15, z_table + 2e-4, np.cos(0.03), np.sin(0.03), 0, 0]
    pen = _settle(env, d, 0.8, after=0.5)
    assert d.ncon >= 2 and pen < 0.02 * tol
    assert d.xmat[env.dropper_b][8] > 0.99  # resting against the bore
    # full squeeze: the thumb presses the bulb wall to the end of its stroke
    d = _data(env, thumb=bdt.SQUEEZE_FLEX)
    pen = _settle(env, d, 0.5)
    assert d.qpos[env.bulb_q] > 0.97 * liquid.STROKE and pen < 0.05 * tol
    d = _data(env)  # released: no contact
    _settle(env, d, 0.3)
    assert d.qpos[env.bulb_q] < 0.02 * liquid.STROKE


def test_half_the_tolerance_dispenses(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    m = out["metrics"]
    assert np.all(m["lateral"] <= env.tolerance_m) and np.all(m["depth"] >= bdt.DEPTH_OK)
    assert np.all(m["v_tgt"] >= bdt.V_OK) and np.all(m["v_spill"] <= bdt.SPILL_MAX)


def test_twice_the_tolerance_hits_the_rim(env):
    for s, T in env_cases.twice(NAME):  # at the neck by about decision 30 of 40
        m = jax.tree.map(float, s.metrics)
        assert T == 40
        assert m["v_drop"] >= bdt.V_OK and m["v_tgt"] == 0  # loaded, never dispensed
        assert m["depth"] < bdt.DEPTH_OK and m["lateral"] > env.tolerance_m  # on the lip


def test_liquid_and_hold_failure_modes(env, run):
    early = run(seed=1, n=1, dispense_depth=-0.01)  # squeezed 1 cm above the rim: spilled
    m = early["metrics"]
    assert early["success"][0] == 0 and m["failed"][0] == 1 and m["v_spill"][0] > bdt.SPILL_MAX
    assert m["v_tgt"][0] == 0 and early["decision_steps"][0] < env.max_decisions
    # opening the holding fingers drops the dropper
    s = env.jit_reset(jax.random.key(0))
    open_hand = jnp.zeros(env.action_size).at[6:].set(jnp.array([1.0, bdt.HOLD[1], 0.5, 0.0, 0.0, 0.0]))
    for _ in range(3):
        s = env.jit_step(s, open_hand)
    assert float(s.metrics["dropped"]) == 1 and float(s.metrics["failed"]) == 1 and float(s.done) == 1


def test_master_operator_corrects_with_tremor(env):
    s, T, rec, op = env_cases.rescue(NAME, 1, 0)  # succeeds and hands back: test_envs_tasks.py
    assert op.interface == "master"
    iv = np.array([r["intervened"] for r in rec])
    assert int(np.argmax(iv)) > 10  # nothing to correct at the beaker or while carrying
    assert np.sum(iv[:-1] & ~iv[1:]) >= 1  # hands back once the tip is in the neck
    moved = [r for r in rec if r["intervened"]]
    assert all(not np.allclose(r["executed"][:, :6], r["proposal"][:3, :6]) for r in moved)
    # master motion carries tremor: no two executed steps repeat exactly, unlike keyboard increments
    steps = np.concatenate([r["executed"][:, :3] for r in moved])
    assert len(np.unique(np.round(steps, 7), axis=0)) == len(steps)
    assert all(np.all((r["executed"][:, 6:] >= 0) & (r["executed"][:, 6:] <= 1)) for r in moved)
