"""Rubber stopper insertion: API, contact penetration, tolerance is real, grasp-height failure modes.

One compiled rollout serves every episode here (expert parameters are array
leaves); episodes are capped at 60 decisions (the expert needs about 50).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import rubber_stopper_insertion as rsi
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "rubber_stopper_insertion"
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


def test_constants_and_unknown_tasks(env):
    assert NAME in envs.TASKS and rsi.ENV.default_config().max_decisions == 140 and env.max_decisions == 60
    assert env.tolerance_m == 5e-4 and env.state_size == 19 and env.action_size == 7
    with pytest.raises(KeyError):
        envs.make("no_such_task")


def test_envs_built_alike_share_compiled_functions(env):
    again = envs.make(NAME, max_decisions=60)  # a new env: cheap, nothing mutable shared
    assert again is not env and again == env and hash(again) == hash(env)
    assert again.jit_step is env.jit_step and again.jit_reset is env.jit_reset
    assert again.privileged_size == env.privileged_size
    with pytest.raises(AttributeError, match="max_decisions"):
        again.max_decisions = 10  # options are fixed at construction


def test_safety_layer_refuses_a_non_finite_command_before_it_moves(env):
    s = env.jit_reset(jax.random.key(0))
    p0 = np.asarray(env.arm_state(s.data, env.slots[0])[0])
    stopped = env.jit_step(s, jnp.zeros(7).at[1].set(jnp.nan))
    assert envs.stop_reason(stopped) == "non-finite command" and float(stopped.done) == 1.0
    assert stopped.metrics["fault"] == 1.0
    np.testing.assert_array_equal(np.asarray(stopped.info["arms"][0].pt), p0)  # the target was the held pose
    np.testing.assert_array_equal(np.asarray(stopped.info["arms"][0].g), np.asarray(s.info["arms"][0].g))
    assert np.isfinite(np.asarray(stopped.data.qpos)).all()
    moved = env.jit_step(s, jnp.zeros(7).at[0].set(0.005))
    assert envs.stop_reason(moved) is None and float(moved.done) == 0.0
    np.testing.assert_allclose(np.asarray(moved.info["arms"][0].pt), p0 + [0.005, 0, 0], atol=1e-6)


def test_a_wrist_force_over_the_limit_for_a_control_period_is_a_protective_stop(env):
    """The monitor reads the wrench averaged over the last control period (ArmInfo.fmon / .tmon)."""
    s = env.jit_reset(jax.random.key(0))
    p0 = np.asarray(env.arm_state(s.data, env.slots[0])[0])
    moved = env.jit_step(s, jnp.zeros(7).at[0].set(0.005))
    assert envs.stop_reason(moved) is None and np.linalg.norm(moved.info["arms"][0].fmon) < 0.25 * env.limits.max_force
    arm = s.info["arms"][0]
    pushed = s.replace(info={**s.info, "arms": (arm.replace(fmon=jnp.array([0.0, 0.0, 1.2 * env.limits.max_force])),)})
    stopped = env.jit_step(pushed, jnp.zeros(7).at[0].set(0.005))
    assert envs.stop_reason(stopped) == "force/torque stop" and float(stopped.done) == 1.0
    np.testing.assert_array_equal(np.asarray(stopped.info["arms"][0].pt), p0)  # held, not moved
    twist = jnp.array([1.2 * env.limits.max_torque, 0.0, 0.0])
    twisted = s.replace(info={**s.info, "arms": (arm.replace(tmon=twist),)})
    assert envs.stop_reason(env.jit_step(twisted, jnp.zeros(7))) == "force/torque stop"


def test_a_step_whose_physics_diverges_is_undone_and_ends_the_episode(env):
    """A diverging simulation (here a joint spun at 1e30 rad/s) never yields a NaN observation."""
    s = env.jit_reset(jax.random.key(0))
    spun = s.replace(data=s.data.replace(qvel=s.data.qvel.at[0].set(1e30)))
    out = env.jit_step(spun, jnp.zeros(7).at[0].set(0.005))
    assert envs.stop_reason(out) == "physics diverged" and float(out.done) == 1.0
    np.testing.assert_array_equal(np.asarray(out.data.qpos), np.asarray(spun.data.qpos))  # the step undone
    assert all(np.isfinite(np.asarray(v)).all() for v in out.obs.values())
    assert all(np.isfinite(np.asarray(x)).all() for x in (out.info["arms"][0].fmon, out.info["arms"][0].tmon))
    assert envs.stop_reason(env.jit_step(s, jnp.zeros(7))) is None


def _settle(env, stopper_xyz, seconds, push=0.0):
    """C MuJoCo on the env's own model: arm held by gravity compensation; max penetration after 0.2 s."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    d.qpos[env.bottle_q : env.bottle_q + 7] = [0.1, 0.15, 0.75, 1, 0, 0, 0]
    d.qpos[env.stopper_q : env.stopper_q + 7] = [*stopper_xyz, 1, 0, 0, 0]

    def press(i, d):
        d.xfrc_applied[env.stopper_b, 2] = -push

    return settle(env, m, d, seconds, press), d


def test_resting_penetration_well_below_tolerance(env):
    seated = (0.1, 0.15, 0.75 + rsi.RIM_Z - rsi.FLOOR_DEPTH + 5e-4)
    pen_rest, d = _settle(env, seated, 0.6)
    assert d.ncon > 0 and pen_rest < 0.05 * env.tolerance_m
    pen_push, _ = _settle(env, seated, 0.4, push=10.0)  # pressed in with 10 N
    assert pen_push < 0.2 * env.tolerance_m
    pen_table, d = _settle(env, (-0.1, 0.15, 0.7505), 0.6)  # standing on the table
    assert pen_table < 0.05 * env.tolerance_m
    assert abs(d.qpos[env.stopper_q + 2] - 0.75) < 1e-4  # upright, not sunk


def test_half_the_tolerance_seats_the_plug(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    assert np.all(out["metrics"]["lateral"] <= env.tolerance_m)
    assert np.all(out["metrics"]["depth"] >= rsi.DEPTH_OK)


def test_twice_the_tolerance_jams(env):
    for s, T in env_cases.twice(NAME):
        assert float(s.metrics["depth"]) < rsi.DEPTH_OK  # stuck on the rim
        assert T == env.max_decisions


def test_grasp_height_failure_modes(env, run):
    high = run(seed=1, n=1, grasp_z=0.049)
    assert high["success"][0] == 0 and high["metrics"]["crushed"][0] == 1
    # The jaws meet the shoulder when the plug is about (grasp height - 20 mm) deep: a grasp at
    # 25 mm stops near 6 mm, short of DEPTH_OK (8 mm) by more than the contact margin. (27 mm is
    # the boundary: the expert's firm push seats it at 8.0 mm.)
    low = run(seed=1, n=1, grasp_z=0.025)
    assert low["success"][0] == 0 and low["metrics"]["crushed"][0] == 0
    assert low["metrics"]["phase"][0] >= 1  # it was grasped and carried
    assert low["metrics"]["depth"][0] < rsi.DEPTH_OK - 0.001  # jaws on the shoulder: too shallow


def test_trials_side_by_side_are_the_trials_one_at_a_time(env, run):
    """envs.rollout's batch (experiments.evaluate --num_robots): two trials in a batch of three
    (one padded row) share each decision's policy call and end exactly as one at a time."""
    expert = envs.scripted_expert(NAME, env=env)
    alone = jax.tree.map(np.asarray, envs.rollout(env, expert, jax.random.key(3), num_envs=2, mode="host"))
    side = jax.tree.map(np.asarray, envs.rollout(env, expert, jax.random.key(3), num_envs=2, mode="host", batch=3))
    assert alone["success"].sum() >= 1  # the expert, as the other tests here see it
    np.testing.assert_array_equal(side["success"], alone["success"])
    np.testing.assert_array_equal(side["decision_steps"], alone["decision_steps"])
    for k in ("depth", "lateral"):
        np.testing.assert_allclose(side["metrics"][k], alone["metrics"][k], atol=1e-5)
    with pytest.raises(ValueError, match="batch must be >= 1"):
        envs.rollout(env, expert, jax.random.key(3), num_envs=3, batch=0)
