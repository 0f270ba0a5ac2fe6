"""Pipette transfer and ejection: what is special to it (tests/test_envs_tasks.py checks what every task
must do, on the same env and episodes, tests/env_cases.py): Table II's constants, the rack's holes, the
plunger pressed by the thumb, the phases of a half-tolerance episode, the source's rim stopping a tip
twice the tolerance off, the liquid and ejection failure modes, and a tiny experiments.train run.

One compiled reset/execute serves every episode here; episodes are capped at 70 decisions (the expert
needs 39-52).
"""

import csv
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import liquid
from envs import pipette_transfer_and_ejection as pte
from envs.cameras import ExpertEpisode
from experiments.pipeline import TrainConfig, train
from experiments.tasks import budget
from tests import env_cases
from tests.mj_settle import settle

NAME = "pipette_transfer_and_ejection"


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


def test_constants_the_hand_and_the_rack(env):
    assert NAME in envs.TASKS and NAME not in envs.PLANNED
    b = budget(NAME)  # Table II: 120 Stage-I demonstrations, 15,000 steps, horizon 220
    assert (b.stage1_demos, b.stage1_steps, b.max_horizon) == (120, 15000, 220)
    assert pte.ENV.default_config().max_decisions == b.max_horizon and env.max_decisions == env_cases.CASES[NAME].cap
    assert env.tolerance_m == 5e-3 and env.platform == "ur5e_l20" and env.operator_interface == "master"
    assert env.slots[0].n_g == 6 and env.action_size == 12 and env.state_size == 24
    # the bore admits the tip 5 mm off the axis facing a capsule, and a little more between two
    assert abs(pte.BORE - pte.R_TIP - env.tolerance_m) < 1e-9
    h = pte.holes()
    assert h.shape == (8, 2) and np.min(np.linalg.norm(h[:, None] - h[None], axis=-1) + np.eye(8)) == pte.PITCH
    # source and target: two different holes, not always the same pair
    pairs = set()
    for k in jax.random.split(jax.random.key(5), 6):
        info = env.jit_reset(k).info
        src, tgt = int(info["src"]), int(info["tgt"])
        assert src != tgt
        np.testing.assert_allclose(np.asarray(info["src_xy"]), np.asarray(info["rack_xy"]) + h[src], atol=1e-6)
        pairs.add((src, tgt))
    assert len(pairs) > 1
    with pytest.raises(TypeError):
        envs.scripted_expert(NAME, env=env, squeeze=0.4)  # the dropper's parameter, not this task's


def test_the_thumb_presses_the_plunger_through_its_stroke(env):
    """C MuJoCo on the env's own model from a reset: commanding the pressing flexion drives the plunger
    button to the end of its stroke with shallow contact; the holding pose leaves it released."""
    m, s = env.mj_model, env.slots[0]

    def pressed(thumb):
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(env.jit_reset(jax.random.key(0)).data.qpos)
        g = np.array(pte.HOLD)
        g[1] = thumb
        d.ctrl[s.ee_act] = s.ee_ctrl_offset + s.ee_ctrl_scale * g
        q0 = d.qpos[s.qadr].copy()

        def hold(i, d):  # the arm held in place (joint PD on top of the gravity compensation)
            d.qfrc_applied[s.dadr] += 400 * (q0 - d.qpos[s.qadr]) - 20 * d.qvel[s.dadr]

        pen = settle(env, m, d, 0.5, hold)
        return d.qpos[env.plunger_q], pen

    q, pen = pressed(pte.PRESS_FLEX)
    assert q > 0.97 * liquid.STROKE and pen < 0.05 * env.tolerance_m
    q, _ = pressed(pte.HOLD[1])
    assert q < 0.02 * liquid.STROKE


def test_half_the_tolerance_goes_through_every_phase_in_order(env):
    (ep,) = env_cases.half(NAME)  # succeeds: test_envs_tasks.py
    phase = np.array([float(st.info["phase"]) for st in ep.states])
    assert np.all(np.diff(phase[phase != 2]) >= 0)  # empty, loaded, (in the target), delivered, ejected
    assert set(phase.tolist()) >= {0.0, 1.0, 2.0, 3.0, 4.0}
    m = ExpertEpisode.as_rollout([ep])["metrics"]
    assert m["v_tgt"][0] >= pte.V_OK and m["v_spill"][0] <= pte.SPILL_MAX and m["in_bin"][0] == 1


def test_twice_the_tolerance_stands_on_the_source_rim(env):
    for s, T in env_cases.twice(NAME):
        m = jax.tree.map(float, s.metrics)
        assert T == env_cases.CASES[NAME].twice_decisions
        assert m["phase"] == 0 and m["v_drop"] == 0  # the liquid was never reached
        assert m["src_depth"] < pte.DEPTH_OK and m["src_lateral"] > env.tolerance_m  # on the rim


def _steps(env, s, action, n):
    for _ in range(n):
        s = env.jit_step(s, action)
    return s


def test_liquid_ejection_and_hold_failure_modes(env):
    hold = jnp.zeros(env.action_size).at[6:].set(jnp.asarray(pte.HOLD))
    s0 = env.jit_reset(jax.random.key(0))
    # ejecting before anything is delivered ends the episode
    s = _steps(env, s0, hold.at[8].set(pte.EJECT_CMD), 4)
    assert float(s.metrics["ejected"]) == 1 and float(s.metrics["failed"]) == 1 and float(s.done) == 1
    assert float(s.success) == 0
    # delivered, but ejected away from the bin: the tip comes down on the bench, the episode fails
    info = dict(s0.info, v_tgt=jnp.asarray(1.0), v_src=s0.info["v_src"] - 1.0)
    s = _steps(env, s0.replace(info=info), hold.at[8].set(pte.EJECT_CMD), 8)
    assert float(s.metrics["ejected"]) == 1 and float(s.metrics["in_bin"]) == 0
    assert float(s.metrics["failed"]) == 1 and float(s.success) == 0 and float(s.done) == 1
    # opening the holding fingers drops the pipette
    s = _steps(env, s0, hold.at[9:].set(0.0), 3)
    assert float(s.metrics["dropped"]) == 1 and float(s.metrics["failed"]) == 1 and float(s.done) == 1
    # pressing the plunger with liquid in the tip anywhere but in a tube spills it
    info = dict(s0.info, v_drop=jnp.asarray(1.0), v_src=s0.info["v_src"] - 1.0)
    s = _steps(env, s0.replace(info=info), hold.at[7].set(pte.PRESS_FLEX), 6)
    assert float(s.metrics["v_spill"]) > pte.SPILL_MAX and float(s.metrics["failed"]) == 1
    # pressed and released in air, the empty tip draws nothing
    s = _steps(env, _steps(env, s0, hold.at[7].set(pte.PRESS_FLEX), 4), hold, 4)
    assert float(s.metrics["v_drop"]) == 0 and float(s.info["v_src"]) == pte.V_SRC0


def test_a_tiny_train_run(tmp_path):
    """Demonstrations, Stage I and Stage II with the operator, end to end on this task (tiny model)."""
    cap = env_cases.CASES[NAME].cap  # the same env config: compiled functions shared
    tc = TrainConfig(
        task=NAME,
        preset="tiny",
        robot_minutes=0.05,
        num_demos=1,
        il_steps=10,
        il_batch=8,
        batch=2,
        warmup_steps=1,
        updates_per_robot_s=1.0,
        eval_trials=1,
        max_decisions=cap,
        lockstep=True,
    )
    out = tmp_path / "run"
    res = train(str(out), tc, log=lambda s: None)
    assert (res["task"], res["method"], res["trials"]) == (NAME, "acob", 1)
    assert res["train_robot_minutes"] >= tc.robot_minutes and res["training_episodes"] >= 1
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    assert len(rows) == res["training_episodes"]
    # the tiny Stage-I policy cannot enter a tube within 5 mm on its own: the operator took over
    assert res["interventions"] > 0
    assert json.load(open(out / "results.json")) == res
