"""The two-stage pipeline end to end on the stopper task (tiny model, short episodes), and its pieces.

One run is shared by the module: demonstrations, Stage I, Stage-I evaluation,
Stage II through the actor-learner system with the simulated operator, the
final evaluation and results.json. Episodes are capped at 60 decisions (the
expert needs about 50), the same env the stopper tests compile.
"""

import csv
import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from acob.config import ACoBConfig, get_preset
from acob.state import init_il
from experiments.logs import read_events
from experiments.pipeline import RESULT_KEYS, TrainConfig, evaluate_run, train
from experiments.tasks import TABLE_II, budget
from stream.demos import demo_meta, load_demos
from stream.stage1 import action_fit, demo_dataset, train_stage1
from stream.task_io import TaskIO, model_overrides
from stream.training_log import stage2_episodes

NAME = "rubber_stopper_insertion"
TC = TrainConfig(
    task=NAME,
    preset="tiny",
    robot_minutes=0.15,
    num_demos=2,
    il_steps=40,
    il_batch=16,
    batch=2,
    warmup_steps=2,
    updates_per_robot_s=1.0,
    eval_trials=1,
    max_decisions=60,
    # Lockstep: the learner's updates keep pace with robot time whatever the machine's
    # load, so the trained policy is a learner's (policy_version > 0) by construction.
    lockstep=True,
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    return out, train(out, TC, log=lambda s: None)


def test_table_ii_budgets():
    assert len(TABLE_II) == 9 and set(envs.TASKS) <= set(TABLE_II)
    b = budget(NAME)
    assert (b.sft_demos, b.sft_steps, b.stage1_demos, b.stage1_steps, b.max_horizon) == (150, 25000, 80, 5000, 140)
    with pytest.raises(KeyError, match="Table II"):
        budget("no_such_task")


def test_task_io_maps_are_inverse_and_bounded(run):
    out, _ = run
    _, stats = demo_meta(os.path.join(out, "demos"))
    env = envs.make(NAME, max_decisions=60)
    cfg = get_preset("tiny", **model_overrides(env, get_preset("tiny")))
    io = TaskIO(env, cfg, stats)
    a = jnp.linspace(-1, 1, 4 * 7).reshape(4, 7)
    np.testing.assert_allclose(io.to_model(io.to_env(a)), a, atol=1e-5)
    big = io.to_env(a * 100)  # model outputs beyond [-1, 1] never exceed the demonstrations' range
    np.testing.assert_allclose(big, io.to_env(jnp.sign(a)), atol=1e-6)
    obs = io.obs_from(np.full((3, 19), 1e3), np.full((3, env.privileged_size), -1e6))
    assert obs.state.shape == (3, 19) and float(jnp.abs(obs.state).max()) <= 1.0
    assert float(jnp.abs(obs.privileged).max()) <= 10.0 and obs.tokens.shape == (3, cfg.max_text_tokens)
    with pytest.raises(ValueError, match="does not match"):
        TaskIO(env, get_preset("tiny", max_text_tokens=64), stats)
    with pytest.raises(ValueError, match="cannot hold"):
        TaskIO(env, get_preset("tiny", **{**model_overrides(env), "max_text_tokens": 8}), stats)


def test_power_map_resolves_small_steps_and_inverts(run):
    """TaskIO(action_power=p < 1): zero motion is model zero, the maps invert each other, order is
    kept, a step a hundredth of the range lands p-th-root further from zero than linearly, the
    gripper stays linear, and outputs past [-1, 1] stay in the demonstrations' range."""
    out, _ = run
    _, stats = demo_meta(os.path.join(out, "demos"))
    env = envs.make(NAME, max_decisions=60)
    cfg = get_preset("tiny", **model_overrides(env, get_preset("tiny")))
    lin, pw = TaskIO(env, cfg, stats), TaskIO(env, cfg, stats, action_power=0.5)
    arm = np.asarray(cfg.body_dims_mask())
    a = jnp.linspace(-1, 1, 9 * 7).reshape(9, 7)
    lo, hi = np.asarray(pw.a_lo), np.asarray(pw.a_lo + pw.a_span)
    e = lo + np.linspace(0.0, 1.0, 9)[:, None] * (hi - lo)  # every step in the range
    np.testing.assert_allclose(pw.to_env(pw.to_model(e)), e, atol=1e-6)
    z = np.asarray(pw.to_model(jnp.zeros((1, 7))))[0]
    np.testing.assert_allclose(z[arm], 0.0, atol=1e-7)
    env_a = np.asarray(pw.to_env(a))
    assert np.all(np.diff(env_a, axis=0) >= -1e-9)  # monotone per dim
    np.testing.assert_allclose(env_a[:, ~arm], np.asarray(lin.to_env(a))[:, ~arm], atol=1e-6)
    step = 0.01 * np.asarray(pw.a_scale)  # a hundredth of the range
    m_pw, m_lin = (
        np.asarray(pw.to_model(step[None])),
        np.asarray(lin.to_model(step[None]) - lin.to_model(0 * step[None])),
    )
    np.testing.assert_allclose(m_pw[0, arm], 0.1, rtol=1e-4)
    assert np.all(m_lin[0, arm] < 0.02)  # linearly: 1-2% of the range
    big = np.asarray(pw.to_env(a * 100))
    assert np.all(big >= lo - 1e-7) and np.all(big <= hi + 1e-7)
    with pytest.raises(ValueError, match="action_power"):
        TaskIO(env, cfg, stats, action_power=0.0)


def test_demonstrations_and_norm_stats(run):
    out, _ = run
    meta, stats = demo_meta(os.path.join(out, "demos"))
    eps = load_demos(os.path.join(out, "demos"))
    assert meta["episodes"] == len(eps) == 2 and meta["task"] == NAME and meta["action_size"] == 7
    acts = np.concatenate([e["actions"] for e in eps])
    assert all(float(e["success"]) == 1.0 for e in eps)
    assert all(len(e["state"]) == len(e["actions"]) + 1 for e in eps)
    np.testing.assert_allclose(stats["actions"].mean, acts.mean(0), atol=1e-5)
    assert set(stats) == {"actions", "state", "privileged"}


def test_results_json_and_training_metrics(run):
    out, res = run
    on_disk = json.load(open(os.path.join(out, "results.json")))
    for name in ("results.json", "eval.json", "eval_stage1.json"):  # strict JSON: no NaN, whatever failed
        json.load(open(os.path.join(out, name)), parse_constant=lambda c, name=name: pytest.fail(f"{name} holds {c}"))
    assert set(RESULT_KEYS) <= set(on_disk) and on_disk == res
    assert (res["task"], res["method"], res["ablation"], res["trials"]) == (NAME, "acob", "none", 1)
    assert res["train_robot_minutes"] >= TC.robot_minutes
    assert 0.0 <= res["wilson_low"] <= res["autonomous_success_rate"] <= res["wilson_high"] <= 1.0
    rows = list(csv.DictReader(open(os.path.join(out, "episodes.csv"))))
    eps = stage2_episodes(os.path.join(out, "stream"))
    assert len(rows) == len(eps) == res["training_episodes"] >= 1
    assert res["interventions"] == sum(e["interventions"] for e in eps) == int(rows[-1]["cumulative_interventions"])
    for e in eps:  # the paper's definitions
        assert e["effective_success"] == pytest.approx(e["completion"] - e["intervention_rate"])
        assert e["autonomous_success"] == float(e["completion"] == 1.0 and e["interventions"] == 0)
    assert res["interventions"] > 0  # the tiny Stage-I policy cannot insert within 0.5 mm on its own
    # operator completion: the share of Stage-II episodes that ended in success, assisted or not
    assert res["operator_completion"] == pytest.approx(np.mean([e["completion"] for e in eps]))
    assert float(rows[-1]["operator_completion"]) == pytest.approx(res["operator_completion"])
    # every take-over is recorded with its reason; the operator took over at least once
    assert sum(e["takeovers_tolerance"] + e["takeovers_stall"] for e in eps) >= 1
    # the run's operator takes over by the configured rule (the actor's env reads it from run.json)
    from stream.launch import load_run
    from stream.task_io import task_env

    r = load_run(os.path.join(out, "stream"))
    assert r.spec["extra"]["operator_takeover"] == TC.operator_takeover == "deviation"
    assert task_env(r.cfg, r.spec).operator.op.takeover == "deviation"
    assert (
        task_env(r.cfg, {**r.spec, "extra": {**r.spec["extra"], "operator_takeover": "imminent"}}).operator.op.takeover
        == "imminent"
    )


def test_bc_imitates_the_operators_intent_where_it_corrected(run):
    """With correction_label "intent" (the default) BC's labels are the operator's intended commands
    at the steps it was in control, the keyboard's increments are what the critic scores (a_exec),
    and the policy's own steps imitate what they executed."""
    out, _ = run
    from stream.buffers import ExperienceLog
    from stream.task_io import preloaded_episodes

    stream = os.path.join(out, "stream")
    log = ExperienceLog(stream)
    eps = [log.read(i) for i in range(preloaded_episodes(stream), log.next_index())]
    iv = np.concatenate([e["intervened"] for e in eps]) > 0
    a_exec = np.concatenate([e["a_exec"] for e in eps])
    a_bc = np.concatenate([e["a_bc"] for e in eps])
    assert iv.any() and (~iv).any()
    np.testing.assert_array_equal(a_bc[~iv, 0], a_exec[~iv, 0])  # a decision's own first step
    assert np.mean(np.abs(a_bc[iv, 0] - a_exec[iv, 0]).max(axis=1) > 1e-3) > 0.5  # intent, not the keys
    assert np.abs(a_bc).max() <= 1.0


def test_learner_trained_and_evaluation_used_its_policy(run):
    out, _ = run
    ev = json.load(open(os.path.join(out, "eval.json")))
    assert ev["policy_version"] is not None and ev["policy_version"][1] > 0  # [learner epoch, update step]
    events = []
    for f in os.listdir(os.path.join(out, "tb")):
        events += read_events(os.path.join(out, "tb", f))
    tags = {t for _, t, _ in events}
    assert {"stage1/il_loss", "train/autonomous_success", "train/intervention_rate_rolling"} <= tags
    il = [v for s, t, v in sorted(events) if t == "stage1/il_loss"]
    assert len(il) >= 4 and np.all(np.isfinite(il)) and il[-1] < il[0]  # Stage I learns


def test_rerun_resumes_without_new_experience(run):
    out, res = run
    n = len(stage2_episodes(os.path.join(out, "stream")))
    again = train(out, TC, log=lambda s: None)
    assert len(stage2_episodes(os.path.join(out, "stream"))) == n
    assert {k: again[k] for k in RESULT_KEYS} == {k: res[k] for k in RESULT_KEYS}
    with pytest.raises(ValueError, match="different config"):
        train(out, TC.__class__(**{**TC.__dict__, "robot_minutes": 1.0}), log=lambda s: None)


def test_zero_robot_minutes_evaluates_the_stage1_policy(run, tmp_path):
    out, _ = run
    out2 = str(tmp_path / "zero")
    # A control arm's way: the same Stage I, copied from the run (--stage1_from), not retrained.
    tc = dataclasses.replace(
        TC, method="stage1_only", robot_minutes=0.0, demos=os.path.join(out, "demos"), stage1_from=out
    )
    with pytest.raises(ValueError, match="il_steps"):
        train(str(tmp_path / "other"), dataclasses.replace(tc, il_steps=TC.il_steps + 1), log=lambda s: None)
    res = train(out2, tc, log=lambda s: None)
    assert sorted(os.listdir(os.path.join(out2, "stage1"))) == sorted(os.listdir(os.path.join(out, "stage1")))
    assert open(os.path.join(out2, "eval_stage1.json")).read() == open(os.path.join(out, "eval_stage1.json")).read()
    ev = json.load(open(os.path.join(out2, "eval.json")))
    assert ev["policy_version"] is None and res["training_episodes"] == 0 and res["trials"] == 1
    assert res["train_robot_minutes"] == 0.0
    # the final policy is the copied Stage I: same trial outcome on the same reset
    assert res["autonomous_success_rate"] == res["stage1_autonomous_success_rate"]


def test_a_control_arm_that_never_changed_its_policy_reuses_the_stage1_evaluation(run, tmp_path):
    """stage1_only through Stage II publishes Stage I's LoRA bit for bit, so its final evaluation on
    the same resets is the Stage-I one, reused and marked so; an arm whose policy moved evaluates."""
    out, res_acob = run
    tc = dataclasses.replace(
        TC, method="stage1_only", robot_minutes=0.05, demos=os.path.join(out, "demos"), stage1_from=out
    )
    res = train(str(tmp_path / "control"), tc, log=lambda s: None)
    ev = json.load(open(os.path.join(tmp_path, "control", "eval.json")))
    s1 = json.load(open(os.path.join(out, "eval_stage1.json")))
    assert res["training_episodes"] > 0 and ev["policy_version"] is not None
    assert ev["reused_stage1_evaluation"] is True and ev["success"] == s1["success"]
    assert "reused_stage1_evaluation" not in json.load(open(os.path.join(out, "eval.json")))


def test_four_robots_on_the_stopper_commit_their_own_episodes_with_each_decisions_policy(run, tmp_path):
    """--num_robots=4 on an MJX task (issue 28): every robot's episodes are committed under their
    own ids, robot minutes are summed over robots, and each decision's policy version is stored."""
    from stream.buffers import ExperienceLog
    from stream.task_io import preloaded_episodes

    out, _ = run
    four = str(tmp_path / "four")
    tc = dataclasses.replace(TC, num_robots=4, demos=os.path.join(out, "demos"), stage1_from=out)
    res = train(four, tc, log=lambda s: None)
    rows = list(csv.DictReader(open(os.path.join(four, "episodes.csv"))))
    assert res["num_robots"] == 4 and {int(r["robot"]) for r in rows} == {0, 1, 2, 3}
    assert res["train_robot_minutes"] == pytest.approx(sum(int(r["low_level_steps"]) for r in rows) / 15 / 60)
    log = ExperienceLog(os.path.join(four, "stream"))
    online = log.indices()[preloaded_episodes(os.path.join(four, "stream")) :]
    assert len(online) == len(rows) >= 4
    eps = [log.read(i) for i in online]
    assert sorted(int(e["robot"][0]) for e in eps) == sorted(int(r["robot"]) for r in rows)
    for e, r in zip(eps, rows):
        assert len(e["policy_step"]) == len(e["a_exec"]) and (np.diff(e["policy_step"]) >= 0).all()
        assert int(r["policy_step_last"]) == int(e["policy_step"][-1])
    # Lockstep paces the learner by committed robot time: the first episode committed ran all its
    # decisions before anything was, so with Stage I's version only (tests/test_many_robots.py
    # checks that later episodes run the learner's versions).
    assert (eps[0]["policy_step"] == 0).all()


def test_robots_of_one_actor_share_compiled_functions_but_not_the_operators_episode(run):
    """ActorEnv.for_robot (issue 28): another robot's env runs the first one's compiled programs
    (at 64 robots on a GPU, per-robot copies compiled for minutes) with an operator of its own
    episode state."""
    from stream.launch import load_run
    from stream.task_io import task_env
    from tests.conftest import count_compiles

    r = load_run(os.path.join(run[0], "stream"))
    first = task_env(r.cfg, r.spec)
    other = first.for_robot()
    state = first.env.jit_reset(jax.random.key(3))
    prop = np.zeros((r.cfg.horizon, first.env.action_size), np.float32)
    rng = np.random.default_rng(0)
    first.operator(state, prop, rng)
    first.obs_fn(state), first.to_model(prop)
    assert len(first.operator.op.records) == 1 and other.operator.op.records == []
    assert count_compiles(lambda: (other.operator(state, prop, rng), other.obs_fn(state), other.to_model(prop))) == 0
    assert len(first.operator.op.records) == len(other.operator.op.records) == 1
    other.operator.reset()
    assert other.operator.op.records == [] and len(first.operator.op.records) == 1


def test_replayed_variants_are_evaluated_on_the_paired_resets_without_touching_the_run(run):
    """experiments.stage2_replay's parts: each variant replayed from the same start, then its policy
    evaluated on the Stage-I evaluation's resets; a variant that BC-imitates nothing but the
    policy's own rows keeps the LoRA's B factors moving; the run's files stay as they were."""
    from acob.lora import lora_is_zero
    from experiments.pipeline import evaluate_lora
    from stream.drift import replayed_policies

    out, _ = run
    before = sorted(os.listdir(os.path.join(out, "stream", "episodes")))
    got = dict(
        (name, (lora, m)) for name, lora, m in replayed_policies(out, cycles=2, variants=["bc_own", "full_replay"])
    )
    assert set(got) == {"bc_own", "full_replay"}
    for lora, m in got.values():
        assert not lora_is_zero(lora) and np.isfinite(m["bc_loss"])
    ev = evaluate_lora(out, got["full_replay"][0], 1)
    s1 = json.load(open(os.path.join(out, "eval_stage1.json")))
    assert ev["trials"] == 1 and set(ev["success"]) <= {0, 1} and s1["trials"] == 1
    assert sorted(os.listdir(os.path.join(out, "stream", "episodes"))) == before
    # --actor_lr replays every variant at another LoRA rate: ten times the rate, about ten times the move.
    _, fast, _ = next(replayed_policies(out, cycles=2, variants=["bc_own"], actor_lr=10 * ACoBConfig().actor_lr))

    def b_norm(lora):
        leaves = jax.tree_util.tree_leaves_with_path(lora)
        return float(sum(np.abs(np.asarray(x)).sum() for p, x in leaves if "_lora_b" in jax.tree_util.keystr(p)))

    assert b_norm(fast) > 5 * b_norm(got["bc_own"][0]) > 0
    with pytest.raises(ValueError, match="unknown replay variants"):
        next(replayed_policies(out, variants=["bogus"]))


def test_evaluating_a_directory_that_is_no_run_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a training run directory"):
        evaluate_run(str(tmp_path), 1)


def test_stage1_imitates_the_expert_on_every_action_dim(run, tmp_path):
    """Regression (issue 11): Stage I must fit the scripted expert's chunks far better than
    predicting their mean on every dim, rotation and gripper included (the run's two demos,
    the tiny model, a bounded number of steps; no wall clock involved)."""
    out, _ = run
    _, stats = demo_meta(os.path.join(out, "demos"))
    env = envs.make(NAME, max_decisions=60)
    cfg = get_preset("tiny", **model_overrides(env, get_preset("tiny")))
    io = TaskIO(env, cfg, stats)
    data = demo_dataset(os.path.join(out, "demos"), io, cfg.horizon)
    # 400 steps at 1e-2 reach at most 0.17x the predict-the-mean MSE on any dim (800 at 5e-3:
    # 0.12x; 300 at 1e-2: 0.29x; 500 at 3e-3: 0.65x, the fit of issue 11's failure): half the
    # bound below.
    acob = ACoBConfig(il_lr=1e-2, il_warmup_steps=50, il_decay_steps=400)
    graphs, il = init_il(cfg, acob, jax.random.key(0))
    before = action_fit(graphs, il, io, data)
    il = train_stage1(graphs, il, acob, data, io, steps=400, batch=32, ckpt_dir=str(tmp_path / "s1"), save_every=10_000)
    fit = action_fit(graphs, il, io, data)
    mse, base = np.asarray(fit["mse"]), np.asarray(fit["mse_predict_mean"])
    assert np.all(base > 1e-3), f"a dim without variation in the demos: {base}"
    assert np.all(mse < 0.35 * base), f"per-dim MSE {mse} vs predict-the-mean {base}"
    assert fit["chunk_mse"] < 0.5 * before["chunk_mse"]


def test_bad_names_are_rejected():
    with pytest.raises(ValueError, match="unknown method"):
        TrainConfig(method="ppo")
    with pytest.raises(ValueError, match="ablations apply"):
        TrainConfig(method="bc_only", ablation="no_actor_bc")
    with pytest.raises(KeyError, match="Table II"):
        TrainConfig(task="nope")
    with pytest.raises(ValueError, match="action_power must be in"):
        TrainConfig(action_power=0.0)
    with pytest.raises(ValueError, match="correction_label must be one of"):
        TrainConfig(correction_label="keys")
    with pytest.raises(ValueError, match="--action_power=1"):
        TrainConfig(action_frame="chunk", robot_minutes=0.0)
    with pytest.raises(ValueError, match="actor_lr must be > 0"):
        TrainConfig(actor_lr=0.0)


def test_actor_lr_sets_stage_twos_rate_and_nothing_else():
    from experiments.pipeline import run_spec

    base, fast = run_spec(TrainConfig()), run_spec(TrainConfig(actor_lr=1e-3))
    assert base.acob.actor_lr == ACoBConfig().actor_lr and fast.acob.actor_lr == 1e-3
    assert fast.acob.replace(actor_lr=base.acob.actor_lr) == base.acob
    assert run_spec(TrainConfig(method="stage1_only", actor_lr=1e-3)).acob.freeze_policy


def test_a_config_written_before_the_power_map_reads_as_linear(tmp_path):
    old = {
        k: v
        for k, v in dataclasses.asdict(TrainConfig()).items()
        if k not in ("action_power", "correction_label", "operator_takeover")
    }
    (tmp_path / "config.json").write_text(json.dumps(old))
    loaded = TrainConfig.load(str(tmp_path / "config.json"))
    assert loaded.action_power == 1.0 and loaded.correction_label == "executed"  # as such runs ran
    assert loaded.operator_takeover == "deviation"
    assert TrainConfig().action_power == 0.5 and TrainConfig().correction_label == "intent"
    assert TrainConfig().operator_takeover == "deviation"
    with pytest.raises(ValueError, match="operator_takeover"):
        TrainConfig(operator_takeover="eager")


def test_image_size_keeps_the_prefix_tokens_and_rejects_a_size_off_the_patch_grid():
    from stream.task_io import image_overrides

    small = get_preset("small")
    kw = image_overrides(small, 128)
    assert kw == {"image_size": 128, "patch_size": 16}
    assert small.replace(**kw).tokens_per_image == small.tokens_per_image
    assert image_overrides(small, None) == {} and image_overrides(small, small.image_size) == {}
    with pytest.raises(ValueError, match="--image_size=100"):
        image_overrides(small, 100)
    with pytest.raises(ValueError, match="image_size must be >= 8"):
        TrainConfig(obs="images", image_size=4)


def test_executed_horizon_keeps_the_episode_length_in_control_steps():
    d = envs.default_config("rubber_stopper_insertion")
    for he in (1, 2, 4):
        ov = TrainConfig(executed_steps=he).env_overrides
        assert ov["executed_steps"] == he and ov["max_decisions"] * he >= d.max_decisions * d.executed_steps
        assert (ov["max_decisions"] - 1) * he < d.max_decisions * d.executed_steps
    assert TrainConfig().env_overrides == {}
    assert TrainConfig(executed_steps=2, max_decisions=7).env_overrides["max_decisions"] == 7
    with pytest.raises(ValueError, match="exceeds the tiny preset's chunk"):
        TrainConfig(executed_steps=get_preset("tiny").horizon + 1)


def test_conrft_runs_its_offline_stage_then_learns_online(run, tmp_path):
    """conrft end to end on the run's demos and Stage I: the offline Cal-QL cycles come first (no
    robot time), then online cycles paced by robot time; the evaluation uses the last policy."""
    out, _ = run
    out2 = str(tmp_path / "conrft")
    shutil.copytree(os.path.join(out, "stage1"), os.path.join(out2, "stage1"))
    tc = dataclasses.replace(TC, method="conrft", offline_cycles=10, demos=os.path.join(out, "demos"))
    res = train(out2, tc, log=lambda s: None)
    ev = json.load(open(os.path.join(out2, "eval.json")))
    assert ev["policy_version"][1] > 10  # the offline stage's 10 updates, then online ones
    events = []
    for f in os.listdir(os.path.join(out2, "tb")):
        events += read_events(os.path.join(out2, "tb", f))
    assert sorted(s for s, t, _ in events if t == "learner/cql_penalty") == [10]  # logged every 10th update
    assert res["training_episodes"] > 0 and res["train_robot_minutes"] >= TC.robot_minutes


def test_robo_dopamine_learns_from_a_progress_reward_fitted_on_one_demonstration(run, tmp_path):
    """conrft's two stages with the TD reward replaced by the change of a progress model's
    prediction, fitted on one demonstration's frozen prefix features before Stage II."""
    from acob import progress
    from stream.layout import RunLayout

    out, _ = run
    out2 = str(tmp_path / "robo_dopamine")
    shutil.copytree(os.path.join(out, "stage1"), os.path.join(out2, "stage1"))
    tc = dataclasses.replace(TC, method="robo_dopamine", offline_cycles=4, demos=os.path.join(out, "demos"))
    lines = []
    res = train(out2, tc, log=lines.append)
    stream_dir = os.path.join(out2, "stream")
    assert json.load(open(RunLayout(stream_dir).run_json))["stream"]["reward"] == "progress"
    params = progress.load(RunLayout(stream_dir).progress_model)
    feat = np.load(os.path.join(stream_dir, "episodes", "ep_00000000.npz"))["feat"]
    assert params["mu"].shape == (feat.shape[-1],)  # fitted on the features the critics read
    fit = next(s for s in lines if s.startswith("progress model:"))
    assert "one demonstration" in fit
    ev = json.load(open(os.path.join(out2, "eval.json")))
    assert ev["policy_version"][1] > 4 and res["training_episodes"] > 0


def test_hil_serl_trains_its_sac_agent_one_step_at_a_time_and_resumes(run, tmp_path):
    out, _ = run
    out2 = str(tmp_path / "hil")
    tc = dataclasses.replace(TC, method="hil_serl", robot_minutes=0.05, demos=os.path.join(out, "demos"))
    res = train(out2, tc, log=lambda s: None)
    rows = stage2_episodes(os.path.join(out2, "stream"))
    assert rows and sum(r["low_level_steps"] for r in rows) >= 0.05 * 60 * 15
    ev = json.load(open(os.path.join(out2, "eval.json")))
    updates = ev["policy_version"][0]
    assert updates >= 1 and res["trials"] == 1 and not os.path.exists(os.path.join(out2, "eval_stage1.json"))
    again = train(out2, tc, log=lambda s: None)  # resumes: nothing new to act, same policy and result
    assert len(stage2_episodes(os.path.join(out2, "stream"))) == len(rows)
    assert {k: again[k] for k in RESULT_KEYS} == {k: res[k] for k in RESULT_KEYS}


def test_stage2_drift_replays_the_run_without_touching_it(run):
    """experiments.stage2_drift's table (stream/drift.py) on the module's run: each variant from the
    same Stage-II start, the noise floor of Stage I, the run's files left as they were."""
    from stream.drift import drift_table

    out, _ = run
    before = sorted(os.listdir(os.path.join(out, "stream", "episodes")))
    table = drift_table(out, cycles=3, states=8, variants=["bc_demos", "full"], log=lambda s: None)
    assert set(table) == {"noise_floor", "setup", "bc_demos", "full"}
    assert table["setup"]["online_transitions"] > 0 and table["setup"]["demo_transitions"] > 0
    assert table["noise_floor"]["drift_demo"] > 0  # two noise draws of Stage I differ
    for name in ("bc_demos", "full"):
        row = table[name]
        assert all(np.isfinite(row[k]) and row[k] >= 0 for k in ("drift_demo", "drift_online", "gripper_demo"))
        assert row["drift_demo"] > 0  # three cycles moved theta off the reference
        # same noise: the reference's step size is Stage I's, the same for every variant
        assert row["arm_step_ref_demo"] == pytest.approx(table["bc_demos"]["arm_step_ref_demo"])
        assert row["arm_step_demo"] != row["arm_step_ref_demo"]
    assert sorted(os.listdir(os.path.join(out, "stream", "episodes"))) == before
    with pytest.raises(ValueError, match="unknown drift variants"):
        drift_table(out, variants=["bogus"])


def test_an_openpi_client_gets_the_library_policys_chunk_and_errors_it_can_read(run, tmp_path):
    """experiments.serve's server, driven by the real openpi client over loopback."""
    import msgpack
    import websockets.sync.client
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from websockets.exceptions import InvalidStatus

    from acob.lora import to_pure
    from experiments.pipeline import run_policy, served_policy
    from stream.layout import RunLayout
    from stream.policy import FileTransport, PolicyPublisher
    from stream.serve import PolicyServer
    from stream.stage1 import make_policy

    out, _ = run
    env = envs.make(NAME, max_decisions=60)
    s = env.jit_reset(jax.random.key(5))
    obs = {
        "observation/state": np.asarray(s.obs["state"]),  # openpi's key for ours, "state"
        "privileged": np.asarray(s.obs["privileged"]),
        "prompt": env.instruction,
        "seed": 11,
    }
    latest, stage1 = run_policy(out, "latest"), run_policy(out, "stage1")
    assert latest.version is not None and stage1.version is None

    def library_chunk(rp):
        return np.asarray(make_policy(None, rp.setup.graphs, rp.setup.io, rp.il.params, rp.lora)(s, jax.random.key(11)))

    with PolicyServer(served_policy(out, "latest"), port=0, api_key="secret") as server:
        assert server.host == "127.0.0.1"
        client = WebsocketClientPolicy("127.0.0.1", server.port, api_key="secret")
        meta = client.get_server_metadata()
        assert meta["task"] == NAME and meta["observation"]["state"]["shape"] == [19]
        H = get_preset("tiny").horizon
        assert meta["aliases"]["observation/state"] == "state" and meta["horizon"] == H
        got = client.infer(obs)
        assert got["actions"].shape == (H, 7) and got["actions"].dtype == np.float32
        np.testing.assert_allclose(got["actions"], library_chunk(latest), atol=1e-6)
        assert got["policy_version"] == str(latest.version) and got["server_timing"]["infer_ms"] > 0
        with pytest.raises(RuntimeError, match=r"observation 'state': expected float of shape \[19\]"):
            client.infer({**obs, "observation/state": np.zeros(18, np.float32)})
        with pytest.raises(RuntimeError, match="missing observation 'privileged'"):
            client.infer({k: v for k, v in obs.items() if k != "privileged"})
        with pytest.raises(RuntimeError, match="non-finite"):
            client.infer({**obs, "privileged": np.full_like(obs["privileged"], np.nan)})
        with pytest.raises(RuntimeError, match="follows one instruction"):
            client.infer({**obs, "prompt": "pour the acid"})
        # What openpi's client will not send, sent raw: object arrays, lying shapes, garbage, text.
        with websockets.sync.client.connect(
            f"ws://127.0.0.1:{server.port}", additional_headers={"Authorization": "Api-Key secret"}
        ) as raw:
            raw.recv()  # the metadata
            obj = {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}
            lying = {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "<f4", b"shape": [19]}
            for message, says in [
                (msgpack.packb({"state": obj}), "dtype object refused"),
                (msgpack.packb({"state": lying}), "holds 8 bytes"),
                (b"\xc1 not msgpack", "cannot decode"),
                ("a text message", "msgpack bytes"),
            ]:
                raw.send(message)
                assert says in raw.recv()
        # The connection still serves after every refusal, and the same seed gives the same chunk.
        np.testing.assert_array_equal(client.infer(obs)["actions"], got["actions"])
        unseeded = [client.infer({k: v for k, v in obs.items() if k != "seed"})["actions"] for _ in range(2)]
        assert not np.allclose(unseeded[0], unseeded[1])  # the server's own noise stream moves on
        with pytest.raises(InvalidStatus, match="401"):
            WebsocketClientPolicy("127.0.0.1", server.port, api_key="wrong")
        assert server.errors == 8

    with PolicyServer(served_policy(out, "stage1"), port=0) as server:
        got = WebsocketClientPolicy("127.0.0.1", server.port).infer(obs)
        np.testing.assert_allclose(got["actions"], library_chunk(stage1), atol=1e-6)
        assert got["policy_version"] == "stage1"

    # --follow: a new publication is swapped in between two requests, never inside one.
    copy = str(tmp_path / "run")
    shutil.copytree(out, copy)
    served = served_policy(copy, "latest", follow=True)
    with PolicyServer(served, port=0) as server:
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        before = client.infer(obs)
        bumped = jax.tree.map(lambda x: x + 0.05, to_pure(latest.lora))
        v = PolicyPublisher(FileTransport(RunLayout(os.path.join(copy, "stream")).policy)).publish(
            7, bumped, block=True
        )
        served.refresh()
        after = client.infer(obs)
        assert before["policy_version"] == str(latest.version) and after["policy_version"] == str(v)
        assert not np.allclose(after["actions"], before["actions"])
    served.subscriber.close()
    with pytest.raises(ValueError, match="follow serves the latest"):
        served_policy(out, "stage1", follow=True)


def test_a_real_robot_refuses_a_run_that_observes_the_simulators_object_poses(run):
    import subprocess
    import sys

    out, _ = run
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run(
        [sys.executable, "-m", "experiments.robot", "--robot=ur5e", "--host=192.168.1.10", f"--run={out}"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=root,
        env=dict(os.environ, PYTHONPATH=root, JAX_PLATFORMS="cpu"),
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "needs a run trained on images" in r.stderr.strip().splitlines()[-1]
