"""Methods and ablations map to learner switches, and the switches change what the actor optimises."""

import dataclasses

import pytest

from experiments.methods import ABLATIONS, METHODS, method_spec


def test_every_method_and_ablation_is_a_valid_config():
    for m in METHODS:
        assert method_spec(m).acob is not None
    for a in ABLATIONS:
        assert method_spec("acob", a).acob is not None
    with pytest.raises(ValueError, match="unknown method"):
        method_spec("ppo")
    with pytest.raises(ValueError, match="apply to method 'acob'"):
        method_spec("conrft", "no_actor_bc")


def test_switches_follow_the_paper():
    full = method_spec("acob").acob
    assert full.lambda_rank == 50.0 and full.actor_weights == (0.25, 0.5, 0.25)
    assert method_spec("acob", "no_critic_preference").acob.lambda_rank == 0.0
    assert method_spec("acob", "no_critic_preference").acob.paired_comparison == "aggregated_q"
    w = method_spec("acob", "no_actor_bc").acob.actor_weights
    assert w[0] == 0 and w[1] == pytest.approx(2 / 3) and w[2] == pytest.approx(1 / 3)
    assert method_spec("acob", "no_relative_advantage").acob.policy_signal == "q_max"
    c = method_spec("conrft")
    on, off = c.acob, c.offline
    for cfg in (on, off):  # no ACoB ranking, relative advantage, reference term or behaviour mask
        assert cfg.lambda_rank == 0 and cfg.policy_signal == "q_max" and cfg.actor_weights[2] == 0
        assert cfg.bc_mask == "corrections"
    assert off.actor_weights[0] == pytest.approx(10 * off.actor_weights[1]) and off.cql_alpha == 0.1  # beta 1, eta 0.1
    assert on.actor_weights[1] == pytest.approx(2 * on.actor_weights[0]) and on.cql_alpha == 0  # beta 0.5, eta 1
    assert c.offline_cycles > 0 and c.demo_fraction == 0.5 and c.stage1
    d = method_spec("robo_dopamine")  # conrft's learner exactly, with the progress reward
    assert dataclasses.replace(d, reward="env") == c and d.reward == "progress" and c.reward == "env"
    assert not method_spec("bc_only").online
    h = method_spec("hil_serl")
    assert not h.stage1 and h.demo_fraction == 0.5 and h.agent == "sac"


def test_the_bc_baselines_take_the_sft_budget_and_pi0_bc_the_pi0_model(tmp_path):
    from acob.config import get_preset
    from experiments.pipeline import TrainConfig, il_steps_for
    from experiments.tasks import budget

    for m in ("bc_only", "pi0_bc"):
        s = method_spec(m)
        assert not s.online and s.stage1 and s.sft_budget
        assert il_steps_for(TrainConfig(method=m)) == budget("rubber_stopper_insertion").sft_steps
    assert dict(method_spec("pi0_bc").model) == {"variant": "pi0"} and method_spec("bc_only").model == ()
    assert il_steps_for(TrainConfig()) == budget("rubber_stopper_insertion").stage1_steps
    assert get_preset("small", **dict(method_spec("pi0_bc").model)).variant == "pi0"


def test_each_method_runs_at_its_own_pace_unless_the_run_says_otherwise():
    """HIL-SERL's and ConRFT's learners run freely (an update per control step and more); ACoB's at
    2 CTA cycles per robot second. TrainConfig resolves "method" to the number config.json keeps."""
    from experiments.methods import ACOB_PACE, SERL_PACE
    from experiments.pipeline import TrainConfig

    assert method_spec("hil_serl").updates_per_robot_s == SERL_PACE == 15.0
    assert method_spec("conrft").updates_per_robot_s == SERL_PACE
    assert method_spec("acob").updates_per_robot_s == method_spec("stage1_only").updates_per_robot_s == ACOB_PACE
    assert TrainConfig(method="hil_serl").updates_per_robot_s == 15.0
    assert TrainConfig().updates_per_robot_s == 2.0
    assert TrainConfig(method="hil_serl", updates_per_robot_s=3.0).updates_per_robot_s == 3.0
    assert TrainConfig(method="hil_serl", updates_per_robot_s=None).updates_per_robot_s is None  # unpaced
    with pytest.raises(ValueError, match="updates_per_robot_s"):
        TrainConfig(updates_per_robot_s="fast")


def test_a_run_can_give_acob_the_progress_reward_and_nothing_else_changes():
    """--reward replaces only the TD target's reward of the method's spec; a bad name or the SAC
    agent (which has no progress model) is refused with the flag named."""
    from experiments.pipeline import TrainConfig, run_spec

    base, dense = run_spec(TrainConfig()), run_spec(TrainConfig(reward="progress"))
    assert base.reward == "env" and dense.reward == "progress"
    assert dataclasses.replace(dense, reward="env") == base
    assert run_spec(TrainConfig(method="robo_dopamine", reward="env")) == run_spec(TrainConfig(method="conrft"))
    for bad in (dict(reward="shaped"), dict(method="hil_serl", reward="progress")):
        with pytest.raises(ValueError, match="--reward"):
            TrainConfig(**bad)
