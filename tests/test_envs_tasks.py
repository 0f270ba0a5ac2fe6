"""What every task must do (each of envs.TASKS, one parametrised module): its sizes and API, resets
in range, contact penetration resting and pressed, 0.5x the tolerance succeeds and 2x fails, the
simulated operator rescues the 2x policy and hands back, the cameras see the task.

Each task's env and episodes come from tests/env_cases.py, shared with the task's own file
(tests/test_envs_<task>.py, which keeps what is special to it): conftest.py runs all of one
task's tests in one worker, so each episode and compile happens once.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.camera_checks import assert_cameras_see_the_task, last_critical
from tests.mj_settle import settle

TASKS = list(env_cases.CASES)


def test_every_implemented_task_has_a_case():
    assert sorted(TASKS) == sorted(envs.TASKS)


@pytest.fixture(scope="module", params=TASKS)
def task(request):
    return request.param


@pytest.fixture(scope="module")
def env(task):
    return env_cases.env(task)


def test_sizes_and_the_api_nest_in_jit_and_vmap(task, env):
    assert env.name == task and task not in envs.PLANNED and env.instruction and env.substeps == 33
    grips = [s.n_g for s in env.slots]
    # Eq. 21 per arm: 18 + n_g state dims and 6 + n_g action dims, arms side by side
    assert env.state_size == sum(18 + g for g in grips) and env.action_size == sum(6 + g for g in grips)
    edges = np.cumsum([0] + [6 + g for g in grips])
    assert env.action_slices() == [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
    keys = jax.random.split(jax.random.key(0), 3)
    st = jax.eval_shape(jax.vmap(env.reset), keys)
    assert st.obs["state"].shape == (3, env.state_size) and st.obs["privileged"].shape == (3, env.privileged_size)
    assert st.reward.shape == st.done.shape == st.success.shape == (3,)
    act = jax.ShapeDtypeStruct((3, env.action_size), jnp.float32)
    # the compiled step nests in a user's jit over vmap (compiler options are top-level only); one
    # trace, since tracing an MJX step costs 15-20 s on two cores and jit_step is step compiled
    nested = jax.eval_shape(jax.jit(jax.vmap(env.jit_step)), st, act)
    assert jax.tree.structure(nested) == jax.tree.structure(st)
    policy = jax.vmap(envs.call_policy, in_axes=(None, 0, 0))
    chunk = jax.eval_shape(policy, envs.scripted_expert(task, env=env), st, jax.random.split(jax.random.key(1), 3))
    assert chunk.shape == (3, 10, env.action_size)
    with pytest.raises(TypeError, match="no option 'no_such_option'"):
        envs.make(task, no_such_option=1)


def test_resets_start_at_rest_near_the_start_pose_and_differ(task, env):
    """Three resets (the compiled reset every episode uses): each arm's TCP within 3 cm (per axis) of
    its start pose, nothing done or succeeded, every free body above the table, and the objects placed
    differently each time."""
    m = env.mj_model
    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    assert free, "a task has loose objects"
    placed = []
    for k in jax.random.split(jax.random.key(2), 3):
        s = env.jit_reset(k)
        q = np.asarray(s.data.qpos)
        assert float(s.success) == 0 and float(s.done) == 0
        for slot, (home, off) in zip(env.slots, zip(env._home_tcp, np.reshape(env.start_tcp_offset(), (-1, 3)))):
            tcp = np.asarray(s.data.site_xpos[slot.tcp])
            assert np.all(np.abs(tcp - (home[0] + off)) < 0.03 + 2e-3), (slot.arm.prefix, tcp)
        z = q[[m.jnt_qposadr[j] + 2 for j in free]]
        assert np.all(z > env.table_z - 1e-3), z
        placed.append(np.concatenate([q[m.jnt_qposadr[j] : m.jnt_qposadr[j] + 2] for j in free]))
    assert np.ptp(np.stack(placed), axis=0).max() > 1e-3


def test_contact_penetration_at_rest_and_pressed_stays_below_the_tolerance(task, env):
    """C MuJoCo on the task's own model, from a reset's placement, every arm held by gravity
    compensation: resting, then with every loose object (free and not held) pressed down with 10 N."""
    m = env.mj_model
    welded = {  # held parts (a weld stands in for a grasp): pressing one only stretches the weld
        int(b)
        for e in range(m.neq)
        if m.eq_type[e] == mujoco.mjtEq.mjEQ_WELD and m.eq_active0[e]
        for b in (m.eq_obj1id[e], m.eq_obj2id[e])
    }
    free_bodies = [
        int(m.jnt_bodyid[j])
        for j in range(m.njnt)
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and int(m.jnt_bodyid[j]) not in welded
    ]

    def placed():
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(env.jit_reset(jax.random.key(3)).data.qpos)
        return d

    def press(i, d):
        for b in free_bodies:
            d.xfrc_applied[b, 2] = -10.0

    rest = settle(env, m, placed(), 0.6)  # (a task whose parts are all held may have no contact)
    assert rest < 0.05 * env.tolerance_m, rest
    pressed = settle(env, m, placed(), 0.4, press)
    assert pressed < 0.2 * env.tolerance_m, pressed


def test_half_the_tolerance_succeeds_and_the_cameras_see_it(task, env):
    eps = env_cases.half(task)
    out = ExpertEpisode.as_rollout(list(eps))
    assert out["success"].tolist() == [1.0] * len(eps), out["metrics"]
    assert np.all(out["decision_steps"] < env.max_decisions)
    crit = last_critical(env, eps[0]) if env_cases.CASES[task].cameras_at_critical else None
    assert_cameras_see_the_task(env, eps[0], state=crit)  # at reset and at the critical phase (tests/camera_checks.py)


def test_twice_the_tolerance_fails(task, env):
    for s, _ in env_cases.twice(task):
        assert float(s.success) == 0.0, jax.tree.map(float, s.metrics)


def test_the_operator_rescues_the_twice_policy_and_hands_back(task, env):
    handed_back = []
    for key, rng in env_cases.CASES[task].rescue_seeds:
        s, T, rec, op = env_cases.rescue(task, key, rng)
        assert op.interface == env.operator_interface
        assert float(s.success) == 1.0, jax.tree.map(float, s.metrics)
        iv = np.array([r["intervened"] for r in rec])
        assert 0 < iv.sum() < T and len(rec) == T == len(op.records)
        assert op.intervention_steps == env.executed_steps * iv.sum()
        for r in rec:
            assert r["proposal"].shape == (10, env.action_size)
            assert r["executed"].shape == (env.executed_steps, env.action_size)
            if not r["intervened"]:  # the policy's own actions go through untouched
                np.testing.assert_array_equal(r["executed"], r["proposal"][: env.executed_steps])
        handed_back.append(bool(np.sum(iv[:-1] & ~iv[1:])) or not iv[-1])
    assert any(handed_back)  # control goes back to the policy once the critical part is done
