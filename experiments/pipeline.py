"""The two-stage pipeline (Fig. 2, Algorithm 1) as library functions the scripts and notebooks call.

    python -m experiments.collect_demos --task=rubber_stopper_insertion --out=/tmp/demos
    python -m experiments.train --task=rubber_stopper_insertion --preset=tiny --robot_minutes=5 --out=/tmp/run
    python -m experiments.evaluate --run=/tmp/run --trials=20

A run directory (``train --out``) holds:

    config.json       the TrainConfig
    demos/            the demonstrations (stream/demos.py format) unless --demos points elsewhere
    stage1/           orbax checkpoints of Stage I
    stream/           the actor-learner run (run.json, contexts/, episodes/, policy/, checkpoints/)
    tb/, scalars.csv  learner and Stage-I scalars (TensorBoard, long-format CSV)
    episodes.csv      per-episode training metrics over robot minutes (the paper's four, + rolling),
                      with the robot that ran each episode and its first and last policy step
    eval_stage1.json, eval.json   autonomous trials of the Stage-I and the final policy
    results.json      the summary keys of RESULT_KEYS

Every stage is resumable: rerunning the same command skips finished stages and
continues the unfinished one from its files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time

import jax
import numpy as np

import envs
from acob.atomic import atomic_write
from acob.config import get_preset
from acob.lora import lora_is_zero
from acob.metrics import mcnemar_p, paired_counts
from acob.normalize import load_stats
from acob.state import init_il
from envs.operator import TAKEOVER_RULES
from experiments.logs import Progress, ScalarLog, write_csv
from experiments.methods import method_spec
from experiments.tasks import budget
from stream.actor_loop import ActorConfig
from stream.collect import record_demos
from stream.hil_serl import make_eval_policy, run_hil_serl
from stream.launch import init_run, load_run, run_in_process
from stream.layout import RunLayout
from stream.learner_loop import StreamConfig
from stream.policy import FileTransport, latest_lora
from stream.stage1 import (
    PolicyFn,
    action_fit,
    demo_dataset,
    evaluate_policy,
    make_policy,
    record_videos,
    restore_stage1,
    train_stage1,
)
from stream.task_io import (
    ACTION_FRAMES,
    CORRECTION_LABELS,
    TaskIO,
    chunk_frame_stats,
    fit_progress_model,
    image_overrides,
    model_overrides,
    preload_demos,
)
from stream.training_log import committed_robot_minutes, stage2_episodes

__all__ = [
    "DEMO_SEED",
    "EVAL_SEED",
    "collect_demos",
    "TrainConfig",
    "il_steps_for",
    "run_spec",
    "train",
    "evaluate_run",
    "run_policy",
    "served_policy",
    "RunPolicy",
    "POLICY_CHOICES",
    "evaluate_lora",
    "stage1_fit",
    "RESULT_KEYS",
]

OBS_KINDS = ("privileged", "images")
# Demonstrations are recorded from seed + DEMO_SEED: resets unlike the evaluation trials'.
DEMO_SEED = 7919
# Both evaluations of a run (Stage I and final) draw their trials from seed + EVAL_SEED: the same
# resets, so they are paired trial by trial (mcnemar_p in results.json).
EVAL_SEED = 1
RESULT_KEYS = (
    "task",
    "method",
    "ablation",
    "autonomous_success_rate",
    "effective_success_rate",
    "interventions",
    "intervention_rate",
    "mean_success_time_s",
    "train_robot_minutes",
    "trials",
    "wilson_low",
    "wilson_high",
)


def _strict(obj):
    """JSON without NaN/Infinity (which strict readers reject): an undefined figure is null."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def _write_json(path: str, obj) -> None:
    atomic_write(path, json.dumps(_strict(obj), indent=1, allow_nan=False))


def _read_json(path: str):
    with open(path) as f:
        return json.load(f)


# ---- demonstrations ----------------------------------------------------------------------------
def collect_demos(task: str, out: str, episodes: int | None = None, log=print, **kw) -> dict:
    """``stream.collect.record_demos`` with Table II's Stage-I demonstration count as the default
    and a progress bar; keyword arguments as there (seed, lateral_error_m, max_attempts,
    env_overrides, render, image_size, noise, num_envs)."""
    episodes = budget(task).stage1_demos if episodes is None else int(episodes)
    prog = Progress(f"demos {task}", episodes, " ep")
    try:
        return record_demos(
            task, out, episodes, on_progress=lambda have, tried: prog.update(have, f"attempts {tried}"), log=log, **kw
        )
    finally:
        prog.close()


# ---- training --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: Stage I, then Stage II for ``robot_minutes`` (methods/ablations by name).

    python -m experiments.train --task=rubber_stopper_insertion --preset=small --robot_minutes=45 --out=runs/rsi
    """

    task: str = "rubber_stopper_insertion"
    preset: str = "tiny"
    method: str = "acob"
    ablation: str = "none"
    robot_minutes: float = 45.0
    demos: str | None = None  # a demo directory; default <out>/demos, collected if missing
    num_demos: int | None = None  # default: Table II (Stage-I demos, or SFT demos for bc_only and pi0_bc)
    il_steps: int | None = None  # default: Table II (Stage-I steps, or SFT steps for bc_only and pi0_bc)
    il_batch: int = 32
    il_lr: float = 1e-3  # Stage-I peak rate (warm-up, then cosine decay over the Stage-I steps)
    il_warmup: int = 100  # Stage-I warm-up steps
    batch: int = 32  # Stage-II B
    # Stage II's LoRA learning rate (default: ACoBConfig.actor_lr). The issue-27 measurements
    # that set the demo's value are in experiments/demo.py.
    actor_lr: float | None = None
    warmup_steps: int = 50
    n_pub: int = 10
    # CTA cycles per second of committed robot time: "method" (default) takes the method's own pace
    # (experiments/methods.py: 2 for ACoB and its control, 15 for hil_serl and conrft, from their
    # papers), resolved here so that config.json records the number; None: unpaced.
    updates_per_robot_s: float | None | str = "method"
    lockstep: bool = True  # the actor also waits for the learner's paced updates (load-independent results)
    eval_trials: int = 20
    # Simulated robots the actor runs side by side (stream.actor_loop.ActorConfig.num_robots):
    # robot minutes are summed over them, and the learner's pace counts them all.
    num_robots: int = 1
    # Actors (each with num_robots robots) as a Ray fleet feeding the one learner over the network
    # link (stream.fleet): robot minutes are summed over them all. 1: one actor in the process.
    num_actors: int = 1
    max_decisions: int | None = None  # cap episodes below Table II's max horizon (quick runs, tests)
    obs: str = "privileged"  # or "images": the rendered wrist and external cameras
    image_shift: int = 4  # Stage-I random-shift augmentation of the images, pixels (stage1.random_shift)
    image_size: int | None = None  # camera resolution with obs="images" (default: the preset's; see image_overrides)
    executed_steps: int | None = None  # H_e, the steps of each chunk executed (default: the task's; the horizon study)
    action_frame: str = "step"  # or "chunk": arm deltas relative to the chunk's start (Stage I only; horizon study)
    # TaskIO's power map of the arm's step deltas (1: linear; stream.task_io.TaskIO documents why
    # a precise task's small steps want p < 1; measured: the cpu preset's stopper Stage I 6/40
    # linear, 38/40 at 0.5, docs/results/rsi_cpu_p05_stage1). A config.json without it predates
    # it: linear.
    action_power: float = 0.5
    # What BC imitates where the simulated operator corrected (stream.task_io.CORRECTION_LABELS):
    # its intent, or its keyboard's executed increments. A config.json without it: "executed".
    correction_label: str = "intent"
    # How eager the simulated operator's take-over is (envs.operator.TAKEOVER_RULES). "imminent"
    # made a 47% Stage I learn on the stopper, but from the 95% Stage I it lost 5 of 40 trials and
    # gained 1 where "deviation" gained 2 and lost 1 (docs/results.md): not yet the default.
    operator_takeover: str = "deviation"
    offline_cycles: int | None = None  # conrft's offline stage (default: the method's, methods.MethodSpec)
    seed: int = 0
    # Another run directory whose Stage I (checkpoint, fit and evaluation) this run starts from
    # instead of training its own: arms of one comparison (acob and its stage1_only control)
    # then refine the very same Stage-I policy. Its Stage-I settings must equal this run's.
    stage1_from: str | None = None

    @property
    def env_overrides(self) -> dict:
        out = {}
        if self.executed_steps is not None:
            # Another H_e keeps the task's episode length in control steps (its time limit).
            d = envs.default_config(self.task)
            out = {
                "executed_steps": int(self.executed_steps),
                "max_decisions": -(-d.max_decisions * d.executed_steps // int(self.executed_steps)),
            }
        if self.max_decisions is not None:
            out["max_decisions"] = int(self.max_decisions)
        return out

    def __post_init__(self):
        spec = method_spec(self.method, self.ablation)  # validates both names
        if self.updates_per_robot_s == "method":
            object.__setattr__(self, "updates_per_robot_s", spec.updates_per_robot_s)
        elif isinstance(self.updates_per_robot_s, str):
            raise ValueError(
                f"updates_per_robot_s must be a number, None or 'method', got {self.updates_per_robot_s!r}"
            )
        budget(self.task)
        if self.task not in envs.TASKS:  # in Table II, but no simulation of it yet
            raise ValueError(f"task {self.task!r} is not implemented in simulation; implemented: {sorted(envs.TASKS)}")
        if self.robot_minutes < 0:
            raise ValueError(f"robot_minutes must be >= 0, got {self.robot_minutes}")
        if self.executed_steps is not None and self.executed_steps > get_preset(self.preset).horizon:
            raise ValueError(
                f"executed_steps={self.executed_steps} exceeds the {self.preset} preset's chunk of "
                f"{get_preset(self.preset).horizon} actions"
            )
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}")
        if self.action_frame == "chunk" and self.robot_minutes > 0:
            raise ValueError(
                "action_frame='chunk' is Stage I only (the horizon study): the stream's actor and "
                "learner act in step-wise deltas; use --robot_minutes=0"
            )
        if not 0.0 < self.action_power <= 1.0:
            raise ValueError(f"action_power must be in (0, 1], got {self.action_power}")
        if self.action_power != 1.0 and self.action_frame != "step":
            raise ValueError(
                f"action_frame='chunk' maps actions linearly: pass action_power=1 (--action_power=1), "
                f"got {self.action_power}"
            )
        if self.correction_label not in CORRECTION_LABELS:
            raise ValueError(f"correction_label must be one of {CORRECTION_LABELS}, got {self.correction_label!r}")
        if self.operator_takeover not in TAKEOVER_RULES:
            raise ValueError(f"operator_takeover must be one of {TAKEOVER_RULES}, got {self.operator_takeover!r}")
        if self.num_actors > 1 and self.method == "hil_serl":
            raise ValueError("num_actors > 1: hil_serl's SAC agent acts through one actor (stream.hil_serl)")
        if self.obs not in OBS_KINDS:
            raise ValueError(f"obs must be one of {OBS_KINDS}, got {self.obs!r}")
        for name, low in (
            ("num_demos", 1),
            ("il_steps", 1),
            ("il_batch", 1),
            ("il_warmup", 0),
            ("batch", 1),
            ("warmup_steps", 0),
            ("n_pub", 1),
            ("eval_trials", 0),
            ("num_robots", 1),
            ("num_actors", 1),
            ("max_decisions", 1),
            ("image_shift", 0),
            ("image_size", 8),
            ("executed_steps", 1),
            ("offline_cycles", 0),
        ):
            v = getattr(self, name)
            if v is not None and v < low:
                raise ValueError(f"{name} must be >= {low}, got {v}")
        if self.actor_lr is not None and not self.actor_lr > 0:
            raise ValueError(f"actor_lr must be > 0, got {self.actor_lr}")
        if not self.il_lr > 0 or (self.updates_per_robot_s is not None and not self.updates_per_robot_s > 0):
            raise ValueError(
                f"il_lr and updates_per_robot_s must be > 0, got {self.il_lr} and {self.updates_per_robot_s}"
            )

    @classmethod
    def load(cls, path: str) -> TrainConfig:
        """A run's config.json, checked (the file's path names any problem)."""
        try:
            with open(path) as f:
                return cls(
                    **{
                        "action_power": 1.0,
                        "correction_label": "executed",
                        "operator_takeover": "deviation",
                        **json.load(f),
                    }
                )
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such file (is this a run directory of experiments.train?)") from None
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"{path}: {e}") from None

    @property
    def use_images(self) -> bool:
        return self.obs == "images"


def _log_episode(out: str, scalars: ScalarLog, prog: Progress, note: str = "") -> dict:
    """After each committed Stage-II episode: episodes.csv, the train/ scalars, the progress line."""
    rows = stage2_episodes(os.path.join(out, "stream"))
    write_csv(os.path.join(out, "episodes.csv"), rows)
    r = rows[-1]
    scalars.write(
        r["episode"],
        {
            f"train/{k}": r[k]
            for k in (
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
        },
    )
    scalars.flush()
    prog.update(
        r["robot_minutes"],
        f"ep {r['episode']} auto {r['autonomous_success_rolling']:.2f} "
        f"intv {r['intervention_rate_rolling']:.2f} {note}",
    )
    return r


def _hil_serl(out: str, tc: TrainConfig, r: RunSetup, *, robot_minutes: float, scalars=None, log=print):
    """hil_serl's online stage (stream.hil_serl), or with robot_minutes=0 its saved state."""
    prog = Progress("hil_serl", tc.robot_minutes, " robot min") if scalars is not None else None
    try:
        return run_hil_serl(
            out,
            task=tc.task,
            env_overrides=tc.env_overrides,
            io=r.io,
            demos_dir=r.demos,
            robot_minutes=robot_minutes,
            updates_per_robot_s=tc.updates_per_robot_s or 2.0,
            use_images=tc.use_images,
            seed=tc.seed,
            operator_takeover=tc.operator_takeover,
            log=lambda s: None,
            on_episode=None if prog is None else lambda e: _log_episode(out, scalars, prog),
        )
    finally:
        if prog is not None:
            prog.close()


def _run_stage2(out: str, tc: TrainConfig, spec, scalars: ScalarLog, log, ray_address=None) -> dict:
    stream_dir = os.path.join(out, "stream")
    done = committed_robot_minutes(stream_dir)
    if done >= tc.robot_minutes:
        log(f"stage II: {done:.2f} robot minutes already committed; skipping")
        return {}
    prog = Progress("stage II", tc.robot_minutes, " robot min")

    def on_metrics(step, m):
        if step % 10 == 0:
            scalars.write(step, {f"learner/{k}": float(v) for k, v in m.items() if np.ndim(v) == 0})

    def on_episode(summary):
        _log_episode(out, scalars, prog, f"policy v{max(summary['policy_versions'])}")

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


@dataclasses.dataclass(frozen=True)
class RunSetup:
    """Everything a training run is built from: its method, env, demonstrations and models."""

    spec: object  # experiments.methods.MethodSpec
    preset: str
    env: object  # envs.ArmEnv
    demos: str  # the demonstrations directory
    overrides: dict  # ModelConfig fields the task fixes (stream.task_io.model_overrides)
    cfg: object  # acob.config.ModelConfig
    io: TaskIO
    graphs: object  # acob.state.Graphs
    il: object  # acob.state.ILState (fresh: restore_stage1 loads a trained one)


def run_spec(tc: TrainConfig):
    """The run's MethodSpec: its method's, with the run's Stage-I schedule and Stage-II rate."""
    spec = method_spec(tc.method, tc.ablation)
    spec = dataclasses.replace(
        spec,
        acob=spec.acob.replace(
            il_lr=tc.il_lr,
            il_warmup_steps=tc.il_warmup,
            il_decay_steps=il_steps_for(tc),
            **({} if tc.actor_lr is None else {"actor_lr": float(tc.actor_lr)}),
        ),
    )
    if tc.offline_cycles is not None:
        if spec.offline is None:
            raise ValueError(f"offline_cycles: method {tc.method!r} has no offline stage (conrft has)")
        spec = dataclasses.replace(spec, offline_cycles=int(tc.offline_cycles))
    return spec


def _setup(out: str, tc: TrainConfig, log=print, collect: bool = True) -> RunSetup:
    """Builds (or reloads) everything a run needs: env, model config, Stage-I state, TaskIO, demos."""
    spec = run_spec(tc)
    b = budget(tc.task)
    preset = tc.preset
    image_kw = image_overrides(get_preset(preset), tc.image_size) if tc.use_images else {}
    image_size = image_kw.get("image_size", get_preset(preset).image_size)
    env = envs.make(
        tc.task, **tc.env_overrides, **({"render": True, "image_size": image_size} if tc.use_images else {})
    )
    demos = tc.demos or os.path.join(out, "demos")
    want = tc.num_demos or (b.sft_demos if spec.sft_budget else b.stage1_demos)
    if (
        not os.path.exists(os.path.join(demos, "meta.json"))
        or _read_json(os.path.join(demos, "meta.json"))["episodes"] < want
    ):
        if not collect:
            if not os.path.exists(os.path.join(demos, "meta.json")):
                raise FileNotFoundError(
                    f"{demos} holds no demonstrations (their norm stats define the model's action space)"
                )
        elif tc.demos:
            log(f"train: {demos} holds fewer than {want} demonstrations; using what it has")
        else:
            collect_demos(
                tc.task,
                demos,
                want,
                seed=tc.seed + DEMO_SEED,
                env_overrides=tc.env_overrides,
                render=tc.use_images,
                image_size=image_size,
                log=log,
            )
    overrides = {**model_overrides(env, get_preset(preset), use_images=tc.use_images), **image_kw, **dict(spec.model)}
    cfg = get_preset(preset, **overrides)
    stats = load_stats(os.path.join(demos, "norm_stats.json"))
    chunk_stats = None
    if tc.action_frame == "chunk":
        path = os.path.join(out, "chunk_norm_stats.json")
        if not os.path.exists(path):
            _write_json(path, chunk_frame_stats(demos, cfg))
        chunk_stats = _read_json(path)
    io = TaskIO(
        env,
        cfg,
        stats,
        use_images=tc.use_images,
        action_frame=tc.action_frame,
        chunk_stats=chunk_stats,
        action_power=tc.action_power,
    )
    graphs, il = init_il(cfg, spec.acob, jax.random.key(tc.seed), use_images=tc.use_images)
    return RunSetup(
        spec=spec, preset=preset, env=env, demos=demos, overrides=overrides, cfg=cfg, io=io, graphs=graphs, il=il
    )


def il_steps_for(tc: TrainConfig) -> int:
    """Stage-I steps of a run: --il_steps, else Table II's (SFT steps for the BC baselines)."""
    b = budget(tc.task)
    sft = method_spec(tc.method, tc.ablation).sft_budget
    return tc.il_steps or (b.sft_steps if sft else b.stage1_steps)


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
    if os.path.exists(os.path.join(out, "stage1")):
        return
    try:
        other = TrainConfig.load(os.path.join(src, "config.json"))
    except FileNotFoundError:
        raise FileNotFoundError(f"--stage1_from={src}: no run there (no config.json)") from None
    differ = [f for f in STAGE1_FIELDS if f != "demos" and getattr(other, f) != getattr(tc, f)]

    def demo_dir(t, run):
        return os.path.realpath(t.demos or os.path.join(run, "demos"))

    if demo_dir(other, src) != demo_dir(tc, out):
        differ.append("demos")
    if differ:
        raise ValueError(f"--stage1_from={src}: its Stage I differs from this run's in {differ}")
    need = [n for n in ("stage1", "eval_stage1.json") if not os.path.exists(os.path.join(src, n))]
    if need:
        raise FileNotFoundError(f"--stage1_from={src}: its Stage I is not finished (no {need})")
    for name in ("eval_stage1.json", "stage1_fit.json"):
        if os.path.exists(os.path.join(src, name)):
            with open(os.path.join(src, name), "rb") as f:
                atomic_write(os.path.join(out, name), f.read())
    tmp = os.path.join(out, ".stage1_copy")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(os.path.join(src, "stage1"), tmp)
    os.replace(tmp, os.path.join(out, "stage1"))  # the checkpoint appears whole or not at all
    log(f"train: Stage I copied from {src}")


def train(out: str, tc: TrainConfig = TrainConfig(), log=print, ray_address: str | None = None) -> dict:
    """Stage I, Stage-I evaluation, Stage II (unless bc_only), final evaluation, results.json.
    ``ray_address``: the Ray cluster a fleet of ``tc.num_actors`` joins (None: a local one)."""
    os.makedirs(out, exist_ok=True)
    cfg_path = os.path.join(out, "config.json")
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
        _write_json(cfg_path, dataclasses.asdict(tc))
    if tc.stage1_from:
        _copy_stage1(tc.stage1_from, out, tc, log)
    r = _setup(out, tc, log)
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
                ckpt_dir=os.path.join(out, "stage1"),
                seed=tc.seed,
                progress=prog,
                image_shift=tc.image_shift,
                on_metrics=lambda s, m: scalars.write(s, {f"stage1/{k}": float(v) for k, v in m.items()}),
            )
            prog.close()
            fit_path = os.path.join(out, "stage1_fit.json")
            if not os.path.exists(fit_path):
                fit = action_fit(graphs, il, io, data, seed=tc.seed)
                _write_json(fit_path, fit)
                log(
                    f"stage I: chunk MSE {fit['chunk_mse']:.4f} (predicting the mean: "
                    f"{fit['chunk_mse_predict_mean']:.4f}); R^2 per dim " + " ".join(f"{r:.2f}" for r in fit["r2"])
                )
        fn = PolicyFn(graphs, io)
        stage1_eval_path = os.path.join(out, "eval_stage1.json")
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
            _write_json(stage1_eval_path, ev)
            log(f"stage I: autonomous success {ev['autonomous_success_rate']:.2f} over {ev['trials']} trials")
        stream_dir = os.path.join(out, "stream")
        if spec.agent == "sac":
            _hil_serl(out, tc, r, robot_minutes=tc.robot_minutes, scalars=scalars, log=log)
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
                unpaced_episodes=_read_json(os.path.join(demos, "meta.json"))["episodes"],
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


# ---- evaluation and results ---------------------------------------------------------------------------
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
    if not os.path.exists(os.path.join(run, "config.json")):
        raise FileNotFoundError(
            f"{run} is not a training run directory (no config.json); pass the --out of experiments.train"
        )
    tc = TrainConfig.load(os.path.join(run, "config.json"))
    r = setup or _setup(run, tc, log, collect=False)
    if r.spec.agent == "sac":
        raise ValueError(f"{run}: method {tc.method!r} acts through its SAC agent, not the VLA policy")
    il = r.il
    if r.spec.stage1:
        il = restore_stage1(os.path.join(run, "stage1"), il)
    stream_dir = os.path.join(run, "stream")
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
    if not os.path.exists(os.path.join(run, "config.json")):
        raise FileNotFoundError(
            f"{run} is not a training run directory (no config.json); pass the --out of experiments.train"
        )
    tc = TrainConfig.load(os.path.join(run, "config.json"))
    seed = tc.seed + EVAL_SEED if seed is None else int(seed)
    r = _setup(run, tc, log, collect=False)
    if r.spec.agent == "sac":
        return _evaluate_sac(run, tc, r, trials, seed, reuse, log)
    rp = run_policy(run, "latest", setup=r)
    env, io, graphs, il, lora, version = r.env, r.io, r.graphs, rp.il, rp.lora, rp.version
    spec = r.spec
    eval_path = os.path.join(run, "eval.json")
    if reuse and os.path.exists(eval_path) and not video:
        prev = _read_json(eval_path)
        if (prev.get("policy_version"), prev.get("trials"), prev.get("seed")) == (
            None if version is None else list(version),
            trials,
            seed,
        ):
            return summarize(run)
    s1_path = os.path.join(run, "eval_stage1.json")
    # The final policy is Stage I's when Stage II never ran or never changed it (the stage1_only
    # control publishes its zero-B LoRA: it adds exactly nothing, as Stage I's adds nothing).
    unchanged = version is None or (lora_is_zero(lora) and lora_is_zero(il.lora["expert"]))
    s1 = _read_json(s1_path) if reuse and unchanged and spec.stage1 and os.path.exists(s1_path) else {}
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
        ev["videos"] = record_videos(env, policy, video, seed, os.path.join(run, "videos"))
    _write_json(eval_path, ev)
    log(
        f"evaluate: autonomous success {ev['autonomous_success_rate']:.2f} "
        f"[{ev['wilson_low']:.2f}, {ev['wilson_high']:.2f}] over {trials} trials (policy v{version})"
    )
    return summarize(run)


def evaluate_lora(run: str, lora, trials: int, *, seed: int | None = None) -> dict:
    """Autonomous trials of the run's Stage-II policy with ``lora`` in place of its learned one (an
    offline replay's, experiments.stage2_replay), on the Stage-I evaluation's resets; writes nothing."""
    tc = TrainConfig.load(os.path.join(run, "config.json"))
    seed = tc.seed + EVAL_SEED if seed is None else int(seed)
    r = _setup(run, tc, lambda s: None, collect=False)
    il = load_run(os.path.join(run, "stream")).il  # the Stage-I weights the actor used
    policy = make_policy(None, r.graphs, r.io, il.params, lora)
    return evaluate_policy(r.env, policy, trials, seed=seed, executed_steps=r.env.executed_steps)


def _evaluate_sac(run: str, tc: TrainConfig, r: RunSetup, trials: int, seed: int, reuse: bool, log) -> dict:
    """evaluate_run for hil_serl: its SAC policy's mean action, one control step per decision."""
    env, act, state, _ = _hil_serl(run, tc, r, robot_minutes=0.0, log=log)
    version = [int(state.step)]
    eval_path = os.path.join(run, "eval.json")
    if reuse and os.path.exists(eval_path):
        prev = _read_json(eval_path)
        if (prev.get("policy_version"), prev.get("trials"), prev.get("seed")) == (version, trials, seed):
            return summarize(run)
    ev = evaluate_policy(env, make_eval_policy(act, r.io, state), trials, seed=seed, executed_steps=1)
    ev["policy_version"], ev["seed"] = version, seed
    _write_json(eval_path, ev)
    log(
        f"evaluate: autonomous success {ev['autonomous_success_rate']:.2f} "
        f"[{ev['wilson_low']:.2f}, {ev['wilson_high']:.2f}] over {trials} trials (SAC update {version[0]})"
    )
    return summarize(run)


def stage1_fit(run: str, demos: str | None = None, *, max_samples: int = 1024) -> dict:
    """``action_fit`` of the run's Stage-I policy on ``demos`` (default: the run's own); the result
    is also written to ``<run>/stage1_fit_<basename of demos>.json``."""
    if not os.path.exists(os.path.join(run, "config.json")):
        raise FileNotFoundError(f"{run} is not a training run directory (no config.json)")
    tc = TrainConfig.load(os.path.join(run, "config.json"))
    r = _setup(run, tc, print, collect=False)
    il = restore_stage1(os.path.join(run, "stage1"), r.il)
    demos = demos or r.demos
    fit = action_fit(r.graphs, il, r.io, demo_dataset(demos, r.io, r.cfg.horizon), max_samples=max_samples)
    fit["demos"] = os.path.abspath(demos)
    _write_json(os.path.join(run, f"stage1_fit_{os.path.basename(os.path.normpath(demos))}.json"), fit)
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
    tc = TrainConfig.load(os.path.join(run, "config.json"))
    rows = stage2_episodes(os.path.join(run, "stream")) if os.path.isdir(os.path.join(run, "stream")) else []
    ev = _read_json(os.path.join(run, "eval.json")) if os.path.exists(os.path.join(run, "eval.json")) else {}
    ev1 = (
        _read_json(os.path.join(run, "eval_stage1.json"))
        if os.path.exists(os.path.join(run, "eval_stage1.json"))
        else {}
    )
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
    _write_json(os.path.join(run, "results.json"), res)
    return res
