"""Readers of a finished (or running) training run directory: its policies, autonomous
evaluations, Stage-I fit, paired comparison and results.json (laid out as experiments.layout.TrainLayout says)."""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from acob.lora import lora_is_zero
from acob.metrics import mcnemar_p, paired_counts
from experiments.layout import RESULT_KEYS, TrainLayout
from experiments.run_config import (
    EVAL_SEED,
    RunSetup,
    TrainConfig,
    hil_serl_stage,
    read_json,
    setup_run,
    write_json,
)
from stream.hil_serl import make_eval_policy
from stream.launch import load_run
from stream.layout import RunLayout
from stream.policy import FileTransport, latest_lora
from stream.stage1 import action_fit, demo_dataset, evaluate_policy, make_policy, record_videos, restore_stage1
from stream.training_log import stage2_episodes

__all__ = [
    "POLICY_CHOICES",
    "RESULT_KEYS",
    "RunPolicy",
    "evaluate_lora",
    "evaluate_run",
    "paired_comparison",
    "run_policy",
    "served_policy",
    "stage1_fit",
    "summarize",
]


@dataclasses.dataclass(frozen=True)
class RunPolicy:
    """A trained run's policy: the weights its actor used, and the expert LoRA on top of them."""

    setup: RunSetup
    il: object  # acob.state.ILState: Stage I's weights (the run's actor's, for an online run)
    lora: object  # the expert LoRA: Stage I's (zero) or the latest Stage-II publication's
    version: object  # stream.policy.PolicyVersion of ``lora``; None for Stage I's
    stream_dir: str


POLICY_CHOICES = ("stage1", "latest")


def run_policy(run: str, which: str = "latest", *, setup: RunSetup | None = None, log=print) -> RunPolicy:
    """The run's Stage-I policy (``which="stage1"``) or its final one (``"latest"``: the newest
    Stage-II publication, Stage I's where Stage II never published)."""
    if which not in POLICY_CHOICES:
        raise ValueError(f"policy must be one of {POLICY_CHOICES}, got {which!r}")
    if not os.path.exists(TrainLayout(run).config):
        raise FileNotFoundError(
            f"{run} is not a training run directory (no config.json); pass the --out of experiments.train"
        )
    tc = TrainConfig.load(TrainLayout(run).config)
    r = setup or setup_run(run, tc, log, collect=False)
    if r.spec.agent == "sac":
        raise ValueError(f"{run}: method {tc.method!r} acts through its SAC agent, not the VLA policy")
    il = r.il
    if r.spec.stage1:
        il = restore_stage1(TrainLayout(run).stage1, il)
    stream_dir = TrainLayout(run).stream
    lora, version = il.lora["expert"], None
    if r.spec.online and os.path.exists(RunLayout(stream_dir).run_json):
        il = load_run(stream_dir).il  # the Stage-I weights the actor used
        lora = il.lora["expert"]  # Stage II never ran (robot_minutes=0): Stage I's, zero LoRA
        if which == "latest" and FileTransport(RunLayout(stream_dir).policy).latest_version() is not None:
            version, lora = latest_lora(RunLayout(stream_dir).policy, il.lora["expert"])
    return RunPolicy(setup=r, il=il, lora=lora, version=version, stream_dir=stream_dir)


def served_policy(run: str, which: str = "latest", *, follow: bool = False, seed: int = 0, log=print):
    """A ``stream.serve.ServedPolicy`` of the run (``experiments.serve``). ``follow``: swap in each
    newly published Stage-II LoRA while serving, through the actor's subscriber."""
    from stream.policy import PolicySubscriber, make_placer
    from stream.serve import ServedPolicy

    if follow and which != "latest":
        raise ValueError("follow serves the latest publication: use it with policy='latest'")
    rp = run_policy(run, which, log=log)
    r = rp.setup
    params = {"prefix": rp.il.params["prefix"], "expert": rp.il.params["expert"]}
    meta = {"run": os.path.abspath(run), "policy": which, "follow": bool(follow)}
    if not follow:
        return ServedPolicy(r.graphs, r.io, params, lora=rp.lora, version=rp.version, seed=seed, metadata=meta)
    sub = PolicySubscriber(
        FileTransport(RunLayout(rp.stream_dir).policy),
        make_placer(rp.il.lora["expert"]),
        initial=(rp.version, rp.lora),
        log=log,
    )
    return ServedPolicy(r.graphs, r.io, params, subscriber=sub, seed=seed, metadata=meta)


def evaluate_run(
    run: str,
    trials: int = 20,
    *,
    seed: int | None = None,
    video: int = 0,
    reuse: bool = False,
    num_robots: int | None = None,
    log=print,
) -> dict:
    """Autonomous trials of the run's final policy; writes eval.json and results.json.

    ``seed``: of the trial resets; default the run's seed + EVAL_SEED, the Stage-I evaluation's,
    so both are paired. ``reuse``: keep an existing eval.json of the same policy version, trials
    and seed. ``num_robots``: trials side by side (default: the run's robots); the trials and
    their resets are the same at any number.
    """
    if not os.path.exists(TrainLayout(run).config):
        raise FileNotFoundError(
            f"{run} is not a training run directory (no config.json); pass the --out of experiments.train"
        )
    tc = TrainConfig.load(TrainLayout(run).config)
    seed = tc.seed + EVAL_SEED if seed is None else int(seed)
    r = setup_run(run, tc, log, collect=False)
    if r.spec.agent == "sac":
        return _evaluate_sac(run, tc, r, trials, seed, reuse, log)
    rp = run_policy(run, "latest", setup=r)
    env, io, graphs, il, lora, version = r.env, r.io, r.graphs, rp.il, rp.lora, rp.version
    spec = r.spec
    eval_path = TrainLayout(run).eval
    if reuse and os.path.exists(eval_path) and not video:
        prev = read_json(eval_path)
        if (prev.get("policy_version"), prev.get("trials"), prev.get("seed")) == (
            None if version is None else list(version),
            trials,
            seed,
        ):
            return summarize(run)
    s1_path = TrainLayout(run).eval_stage1
    # The final policy is Stage I's when Stage II never ran or never changed it (the stage1_only
    # control publishes its zero-B LoRA: it adds exactly nothing, as Stage I's adds nothing).
    unchanged = version is None or (lora_is_zero(lora) and lora_is_zero(il.lora["expert"]))
    s1 = read_json(s1_path) if reuse and unchanged and spec.stage1 and os.path.exists(s1_path) else {}
    if not video and (s1.get("trials"), s1.get("seed")) == (trials, seed):
        # The same policy on the same resets with the same noise: its evaluation already ran, and
        # would give the same trials again.
        ev = dict(s1, reused_stage1_evaluation=True)
    else:
        policy = make_policy(None, graphs, io, il.params, lora)
        ev = evaluate_policy(
            env, policy, trials, seed=seed, executed_steps=env.executed_steps, num_robots=num_robots or tc.num_robots
        )
    ev["policy_version"], ev["seed"] = (None if version is None else list(version)), seed
    if video:
        ev["videos"] = record_videos(env, policy, video, seed, TrainLayout(run).videos)
    write_json(eval_path, ev)
    log(
        f"evaluate: autonomous success {ev['autonomous_success_rate']:.2f} "
        f"[{ev['wilson_low']:.2f}, {ev['wilson_high']:.2f}] over {trials} trials (policy v{version})"
    )
    return summarize(run)


def evaluate_lora(run: str, lora, trials: int, *, seed: int | None = None) -> dict:
    """Autonomous trials of the run's Stage-II policy with ``lora`` in place of its learned one (an
    offline replay's, experiments.stage2_replay), on the Stage-I evaluation's resets; writes nothing."""
    tc = TrainConfig.load(TrainLayout(run).config)
    seed = tc.seed + EVAL_SEED if seed is None else int(seed)
    r = setup_run(run, tc, lambda s: None, collect=False)
    il = load_run(TrainLayout(run).stream).il  # the Stage-I weights the actor used
    policy = make_policy(None, r.graphs, r.io, il.params, lora)
    return evaluate_policy(r.env, policy, trials, seed=seed, executed_steps=r.env.executed_steps)


def _evaluate_sac(run: str, tc: TrainConfig, r: RunSetup, trials: int, seed: int, reuse: bool, log) -> dict:
    """evaluate_run for hil_serl: its SAC policy's mean action, one control step per decision."""
    env, act, state, _ = hil_serl_stage(run, tc, r, robot_minutes=0.0)
    version = [int(state.step)]
    eval_path = TrainLayout(run).eval
    if reuse and os.path.exists(eval_path):
        prev = read_json(eval_path)
        if (prev.get("policy_version"), prev.get("trials"), prev.get("seed")) == (version, trials, seed):
            return summarize(run)
    ev = evaluate_policy(env, make_eval_policy(act, r.io, state), trials, seed=seed, executed_steps=1)
    ev["policy_version"], ev["seed"] = version, seed
    write_json(eval_path, ev)
    log(
        f"evaluate: autonomous success {ev['autonomous_success_rate']:.2f} "
        f"[{ev['wilson_low']:.2f}, {ev['wilson_high']:.2f}] over {trials} trials (SAC update {version[0]})"
    )
    return summarize(run)


def stage1_fit(run: str, demos: str | None = None, *, max_samples: int = 1024) -> dict:
    """``action_fit`` of the run's Stage-I policy on ``demos`` (default: the run's own); the result
    is also written to ``<run>/stage1_fit_<basename of demos>.json``."""
    if not os.path.exists(TrainLayout(run).config):
        raise FileNotFoundError(f"{run} is not a training run directory (no config.json)")
    tc = TrainConfig.load(TrainLayout(run).config)
    r = setup_run(run, tc, print, collect=False)
    il = restore_stage1(TrainLayout(run).stage1, r.il)
    demos = demos or r.demos
    fit = action_fit(r.graphs, il, r.io, demo_dataset(demos, r.io, r.cfg.horizon), max_samples=max_samples)
    fit["demos"] = os.path.abspath(demos)
    write_json(os.path.join(run, f"stage1_fit_{os.path.basename(os.path.normpath(demos))}.json"), fit)
    return fit


def paired_comparison(stage1: dict, final: dict) -> dict:
    """``mcnemar_p`` (exact, one-sided: the final policy better than Stage I) and the discordant
    counts, where both evaluations ran the same trials (same seed and count); else nulls."""
    paired = (
        bool(stage1)
        and bool(final)
        and stage1.get("seed") is not None
        and stage1.get("seed") == final.get("seed")
        and stage1.get("trials") == final.get("trials")
        and "success" in stage1
        and "success" in final
    )
    if not paired:
        return {"paired_trials": 0, "mcnemar_p": None, "gained_trials": None, "lost_trials": None}
    gained, lost = paired_counts(stage1["success"], final["success"])
    return {
        "paired_trials": int(final["trials"]),
        "mcnemar_p": mcnemar_p(stage1["success"], final["success"]),
        "gained_trials": gained,
        "lost_trials": lost,
    }


def summarize(run: str) -> dict:
    """results.json from the run's files (training episodes, evaluations)."""
    lay = TrainLayout(run)
    tc = TrainConfig.load(lay.config)
    rows = stage2_episodes(lay.stream) if os.path.isdir(lay.stream) else []
    ev = read_json(lay.eval) if os.path.exists(lay.eval) else {}
    ev1 = read_json(lay.eval_stage1) if os.path.exists(lay.eval_stage1) else {}
    last = rows[-1] if rows else {}
    nan = float("nan")
    res = {
        "task": tc.task,
        "method": tc.method,
        "ablation": tc.ablation,
        "autonomous_success_rate": ev.get("autonomous_success_rate", nan),
        # Without online training (bc_only, pi0_bc) there are no assisted episodes: effective = autonomous.
        "effective_success_rate": last.get("effective_success_rolling", ev.get("autonomous_success_rate", nan)),
        "interventions": int(last.get("cumulative_interventions", 0)),
        "intervention_rate": last.get("intervention_rate_rolling", 0.0),
        "operator_completion": last.get("operator_completion", nan),
        "mean_success_time_s": ev.get("mean_success_time_s", nan),
        "train_robot_minutes": last.get("robot_minutes", 0.0),
        "trials": ev.get("trials", 0),
        "wilson_low": ev.get("wilson_low", nan),
        "wilson_high": ev.get("wilson_high", nan),
        "stage1_autonomous_success_rate": ev1.get("autonomous_success_rate", nan),
        "stage1_wilson_low": ev1.get("wilson_low", nan),
        "stage1_wilson_high": ev1.get("wilson_high", nan),
        "preset": tc.preset,
        "obs": tc.obs,
        "training_episodes": len(rows),
        "num_robots": tc.num_robots,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    res.update(paired_comparison(ev1, ev))
    # Strict JSON: an undefined figure (no successful trial, no evaluation) is null, not NaN.
    res = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in res.items()}
    write_json(TrainLayout(run).results, res)
    return res
