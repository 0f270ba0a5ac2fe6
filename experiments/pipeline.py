"""The two-stage pipeline (Fig. 2, Algorithm 1) as library functions the scripts and notebooks call.

    python -m experiments.collect_demos --task=rubber_stopper_insertion --out=/tmp/demos
    python -m experiments.train --task=rubber_stopper_insertion --preset=tiny --robot_minutes=5 --out=/tmp/run
    python -m experiments.evaluate --run=/tmp/run --trials=20

A run directory (``train --out``) is laid out as ``experiments.layout.TrainLayout`` says.

Every stage is resumable: rerunning the same command skips finished stages and
continues the unfinished one from its files.
"""

from __future__ import annotations

import dataclasses
import os
import shutil

import numpy as np

from acob.atomic import atomic_write
from experiments.layout import TrainLayout
from experiments.logs import Progress, ScalarLog, write_csv
from experiments.run_config import (
    DEMO_SEED,
    EVAL_SEED,
    OBS_KINDS,
    TrainConfig,
    collect_demos,
    hil_serl_stage,
    il_steps_for,
    read_json,
    run_spec,
    setup_run,
    write_json,
)
from experiments.runs import (
    POLICY_CHOICES,
    RESULT_KEYS,
    RunPolicy,
    evaluate_lora,
    evaluate_run,
    run_policy,
    served_policy,
    stage1_fit,
    summarize,
)
from stream.actor_loop import ActorConfig
from stream.launch import init_run, load_run, run_in_process
from stream.layout import RunLayout
from stream.learner_loop import StreamConfig
from stream.stage1 import PolicyFn, action_fit, demo_dataset, evaluate_policy, make_policy, train_stage1
from stream.task_io import fit_progress_model, preload_demos
from stream.training_log import Stage2Rows, committed_robot_minutes

# The pipeline's face: its steps (train) and, re-exported, the run's configuration
# (experiments.run_config) and readers (experiments.runs) that scripts and notebooks use with it.
__all__ = [
    "DEMO_SEED",
    "EVAL_SEED",
    "OBS_KINDS",
    "POLICY_CHOICES",
    "RESULT_KEYS",
    "RunPolicy",
    "TrainConfig",
    "collect_demos",
    "evaluate_lora",
    "evaluate_run",
    "il_steps_for",
    "run_policy",
    "run_spec",
    "served_policy",
    "stage1_fit",
    "summarize",
    "train",
]


_TRAIN_SCALARS = (
    "robot_minutes",
    "autonomous_success",
    "effective_success",
    "interventions",
    "intervention_rate",
    "cumulative_interventions",
    "autonomous_success_rolling",
    "effective_success_rolling",
    "intervention_rate_rolling",
)


def _episode_logger(out: str, scalars: ScalarLog, prog: Progress):
    """The callback after each committed Stage-II episode: episodes.csv, the train/ scalars of
    every episode committed since the last call, the progress line. It reads only the new
    episodes (stream.training_log.Stage2Rows)."""
    rows, logged = Stage2Rows(TrainLayout(out).stream), 0

    def log_episode(note: str = "") -> dict:
        nonlocal logged
        all_rows = rows.update()
        write_csv(TrainLayout(out).episodes_csv, all_rows)
        for r in all_rows[logged:]:
            scalars.write(r["episode"], {f"train/{k}": r[k] for k in _TRAIN_SCALARS})
        logged = len(all_rows)
        scalars.flush()
        r = all_rows[-1]
        prog.update(
            r["robot_minutes"],
            f"ep {r['episode']} auto {r['autonomous_success_rolling']:.2f} "
            f"intv {r['intervention_rate_rolling']:.2f} {note}",
        )
        return r

    return log_episode


def _run_stage2(out: str, tc: TrainConfig, spec, scalars: ScalarLog, log, ray_address=None) -> dict:
    stream_dir = TrainLayout(out).stream
    done = committed_robot_minutes(stream_dir)
    if done >= tc.robot_minutes:
        log(f"stage II: {done:.2f} robot minutes already committed; skipping")
        return {}
    prog = Progress("stage II", tc.robot_minutes, " robot min")

    def on_metrics(step, m):
        if step % 10 == 0:
            scalars.write(step, {f"learner/{k}": float(v) for k, v in m.items() if np.ndim(v) == 0})

    log_episode = _episode_logger(out, scalars, prog)

    def on_episode(summary):
        log_episode(f"policy v{max(summary['policy_versions'])}")

    try:
        return run_in_process(
            stream_dir,
            robot_minutes=tc.robot_minutes,
            extra_cycles=spec.offline_cycles,
            on_episode=on_episode,
            on_metrics=on_metrics,
            log=log,
            num_actors=tc.num_actors,
            ray_address=ray_address,
        )
    finally:
        prog.close()


# What a Stage I depends on: two runs that agree on these train the same Stage-I policy.
STAGE1_FIELDS = (
    "task",
    "preset",
    "demos",
    "num_demos",
    "il_steps",
    "il_batch",
    "il_lr",
    "il_warmup",
    "obs",
    "image_shift",
    "image_size",
    "executed_steps",
    "action_frame",
    "action_power",
    "max_decisions",
    "eval_trials",
    "seed",
)


def _copy_stage1(src: str, out: str, tc: TrainConfig, log) -> None:
    """Copies ``src``'s Stage I (checkpoint, stage1_fit.json, eval_stage1.json) into ``out``
    unless ``out`` has its own; ``src`` must be a finished Stage I with the same settings."""
    if os.path.exists(TrainLayout(out).stage1):
        return
    try:
        other = TrainConfig.load(TrainLayout(src).config)
    except FileNotFoundError:
        raise FileNotFoundError(f"--stage1_from={src}: no run there (no config.json)") from None
    differ = [f for f in STAGE1_FIELDS if f != "demos" and getattr(other, f) != getattr(tc, f)]

    def demo_dir(t, run):
        return os.path.realpath(t.demos or TrainLayout(run).demos)

    if demo_dir(other, src) != demo_dir(tc, out):
        differ.append("demos")
    if differ:
        raise ValueError(f"--stage1_from={src}: its Stage I differs from this run's in {differ}")
    have, dst = TrainLayout(src), TrainLayout(out)
    need = [os.path.basename(p) for p in (have.stage1, have.eval_stage1) if not os.path.exists(p)]
    if need:
        raise FileNotFoundError(f"--stage1_from={src}: its Stage I is not finished (no {need})")
    for a, b in ((have.eval_stage1, dst.eval_stage1), (have.stage1_fit, dst.stage1_fit)):
        if os.path.exists(a):
            with open(a, "rb") as f:
                atomic_write(b, f.read())
    tmp = os.path.join(out, ".stage1_copy")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(TrainLayout(src).stage1, tmp)
    os.replace(tmp, TrainLayout(out).stage1)  # the checkpoint appears whole or not at all
    log(f"train: Stage I copied from {src}")


def train(out: str, tc: TrainConfig = TrainConfig(), log=print, ray_address: str | None = None) -> dict:
    """Stage I, Stage-I evaluation, Stage II (unless bc_only), final evaluation, results.json.
    ``ray_address``: the Ray cluster a fleet of ``tc.num_actors`` joins (None: a local one)."""
    os.makedirs(out, exist_ok=True)
    cfg_path = TrainLayout(out).config
    if tc.demos is not None and not os.path.exists(os.path.join(tc.demos, "meta.json")):
        raise FileNotFoundError(
            f"--demos={tc.demos}: no demonstrations there (no meta.json); record them with "
            f"python -m experiments.collect_demos --task={tc.task} --out={tc.demos}"
        )
    if os.path.exists(cfg_path):
        prev = TrainConfig.load(cfg_path)
        if prev != tc:
            raise ValueError(
                f"{out} holds a run with a different config; use a new --out or the same flags\n"
                f"  existing: {prev}\n  given:    {tc}"
            )
    else:
        write_json(cfg_path, dataclasses.asdict(tc))
    if tc.stage1_from:
        _copy_stage1(tc.stage1_from, out, tc, log)
    r = setup_run(out, tc, log)
    spec, env, demos, cfg, io, graphs, il = r.spec, r.env, r.demos, r.cfg, r.io, r.graphs, r.il
    scalars = ScalarLog(out)
    try:
        # Stage I: full-parameter flow-matching imitation (hil_serl starts from scratch instead).
        if spec.stage1:
            steps = il_steps_for(tc)
            data = demo_dataset(demos, io, cfg.horizon)
            prog = Progress("stage I", steps, " steps")
            il = train_stage1(
                graphs,
                il,
                spec.acob,
                data,
                io,
                steps=steps,
                batch=tc.il_batch,
                ckpt_dir=TrainLayout(out).stage1,
                seed=tc.seed,
                progress=prog,
                image_shift=tc.image_shift,
                on_metrics=lambda s, m: scalars.write(s, {f"stage1/{k}": float(v) for k, v in m.items()}),
            )
            prog.close()
            fit_path = TrainLayout(out).stage1_fit
            if not os.path.exists(fit_path):
                fit = action_fit(graphs, il, io, data, seed=tc.seed)
                write_json(fit_path, fit)
                log(
                    f"stage I: chunk MSE {fit['chunk_mse']:.4f} (predicting the mean: "
                    f"{fit['chunk_mse_predict_mean']:.4f}); R^2 per dim " + " ".join(f"{r:.2f}" for r in fit["r2"])
                )
        fn = PolicyFn(graphs, io)
        stage1_eval_path = TrainLayout(out).eval_stage1
        if tc.eval_trials and spec.stage1 and not os.path.exists(stage1_eval_path):
            ev = evaluate_policy(
                env,
                make_policy(fn, graphs, io, il.params, il.lora["expert"]),
                tc.eval_trials,
                seed=tc.seed + EVAL_SEED,
                executed_steps=env.executed_steps,
                num_robots=tc.num_robots,
            )
            ev["seed"] = tc.seed + EVAL_SEED
            write_json(stage1_eval_path, ev)
            log(f"stage I: autonomous success {ev['autonomous_success_rate']:.2f} over {ev['trials']} trials")
        stream_dir = TrainLayout(out).stream
        if spec.agent == "sac":
            prog = Progress("hil_serl", tc.robot_minutes, " robot min")
            try:
                log_episode = _episode_logger(out, scalars, prog)
                hil_serl_stage(out, tc, r, robot_minutes=tc.robot_minutes, on_episode=lambda e: log_episode())
            finally:
                prog.close()
        elif spec.online and tc.action_frame == "step":
            ac = ActorConfig(
                executed_steps=env.executed_steps,
                max_decisions=env.max_decisions,
                seed=tc.seed,
                num_robots=tc.num_robots,
            )
            sc = StreamConfig(
                batch=tc.batch,
                warmup_steps=tc.warmup_steps,
                n_pub=tc.n_pub,
                checkpoint_every=100,
                updates_per_robot_s=tc.updates_per_robot_s,
                seed=tc.seed,
                lockstep=tc.lockstep and tc.updates_per_robot_s is not None,
                lockstep_lag=tc.lockstep_lag,  # TrainConfig refuses a lag without lockstep and pacing
                unpaced_episodes=read_json(os.path.join(demos, "meta.json"))["episodes"],
                offline_cycles=spec.offline_cycles,
                reward=spec.reward,
            )
            init_run(
                stream_dir,
                preset=r.preset,
                env_factory="task",
                model_overrides=r.overrides,
                acob=spec.acob,
                acob_offline=spec.offline,
                stream=sc,
                actor=ac,
                il_state=il,
                seed=tc.seed,
                use_images=tc.use_images,
                active_cameras=range(len(env.scene.cameras)) if tc.use_images else None,
                extra={
                    "task": tc.task,
                    "env_overrides": tc.env_overrides,
                    "norm_stats": os.path.abspath(os.path.join(demos, "norm_stats.json")),
                    "action_power": tc.action_power,
                    "correction_label": tc.correction_label,
                    "operator_takeover": tc.operator_takeover,
                },
            )
            codec = load_run(stream_dir).codec
            preload_demos(
                stream_dir,
                demos,
                cfg,
                spec.acob,
                il,
                graphs,
                io,
                codec,
                env.executed_steps,
                as_corrections=spec.demo_fraction > 0,
            )
            if spec.reward == "progress" and not os.path.exists(RunLayout(stream_dir).progress_model):
                fit_progress_model(stream_dir, demos, il, graphs, io, env.executed_steps, log=log)
            learner_summary = _run_stage2(out, tc, spec, scalars, log, ray_address=ray_address)
            if learner_summary:
                scalars.write(
                    int(learner_summary.get("step", 0)), {"system/cta_per_s": learner_summary.get("cta_per_s", 0.0)}
                )
    finally:
        scalars.close()
    if not tc.eval_trials:
        return summarize(out)
    return evaluate_run(out, tc.eval_trials, reuse=True, log=log)
