"""A training run's configuration and what it is built from (env, demonstrations, models,
method spec): shared by the pipeline's steps (experiments.pipeline) and its readers
(experiments.runs), so that neither imports the other's module."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np

import envs
from acob.atomic import atomic_write
from acob.config import get_preset
from acob.normalize import load_stats
from acob.state import init_il
from envs.operator import TAKEOVER_RULES
from experiments.layout import TrainLayout
from experiments.logs import Progress
from experiments.methods import method_spec
from experiments.tasks import budget
from stream.collect import record_demos
from stream.hil_serl import run_hil_serl
from stream.learner_loop import REWARDS
from stream.task_io import (
    ACTION_FRAMES,
    CORRECTION_LABELS,
    TaskIO,
    chunk_frame_stats,
    image_overrides,
    model_overrides,
)

__all__ = [
    "DEMO_SEED",
    "EVAL_SEED",
    "OBS_KINDS",
    "RunSetup",
    "TrainConfig",
    "collect_demos",
    "hil_serl_stage",
    "il_steps_for",
    "read_json",
    "run_spec",
    "setup_run",
    "write_json",
]

OBS_KINDS = ("privileged", "images")
# Demonstrations are recorded from seed + DEMO_SEED: resets unlike the evaluation trials'.
DEMO_SEED = 7919
# Both evaluations of a run (Stage I and final) draw their trials from seed + EVAL_SEED: the same
# resets, so they are paired trial by trial (mcnemar_p in results.json).
EVAL_SEED = 1


def _strict(obj):
    """JSON without NaN/Infinity (which strict readers reject): an undefined figure is null."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def write_json(path: str, obj) -> None:
    atomic_write(path, json.dumps(_strict(obj), indent=1, allow_nan=False))


def read_json(path: str):
    with open(path) as f:
        return json.load(f)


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
    # Pipelined lockstep (stream.learner_loop.StreamConfig.lockstep_lag): each episode start pins the
    # learner's version of all committed robot time but the last this many episodes', so actor and
    # learner overlap; 0: the actor waits for every update (the setting of every result so far).
    lockstep_lag: int = 0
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
    # The TD target's reward (stream.learner_loop.REWARDS; default: the method's): the task's
    # sparse reward, or robo_dopamine's dense progress reward, which acob can be given as well.
    reward: str | None = None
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
        if self.lockstep_lag < 0 or (self.lockstep_lag and not self.lockstep):
            raise ValueError(f"--lockstep_lag={self.lockstep_lag}: must be >= 0 and needs --lockstep")
        if self.lockstep_lag and (self.updates_per_robot_s is None or self.num_actors > 1 or self.method == "hil_serl"):
            raise ValueError(
                f"--lockstep_lag={self.lockstep_lag}: needs paced updates, one actor on the learner's host "
                f"(--num_actors=1) and a VLA learner (not --method=hil_serl)"
            )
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
        if self.reward is not None and (self.reward not in REWARDS or self.method == "hil_serl"):
            raise ValueError(f"--reward={self.reward!r}: must be one of {REWARDS}, for a VLA learner (not hil_serl)")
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


def hil_serl_stage(out: str, tc: TrainConfig, r: RunSetup, *, robot_minutes: float, on_episode=None):
    """hil_serl's online stage (stream.hil_serl) for ``robot_minutes``, or with 0 its saved state;
    ``on_episode`` is called after each committed episode."""
    return run_hil_serl(
        TrainLayout(out).stream,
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
        on_episode=on_episode,
    )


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
    if tc.reward is not None:
        spec = dataclasses.replace(spec, reward=tc.reward)
    return spec


def setup_run(out: str, tc: TrainConfig, log=print, collect: bool = True) -> RunSetup:
    """Builds (or reloads) everything a run needs: env, model config, Stage-I state, TaskIO, demos."""
    spec = run_spec(tc)
    b = budget(tc.task)
    preset = tc.preset
    image_kw = image_overrides(get_preset(preset), tc.image_size) if tc.use_images else {}
    image_size = image_kw.get("image_size", get_preset(preset).image_size)
    env = envs.make(
        tc.task, **tc.env_overrides, **({"render": True, "image_size": image_size} if tc.use_images else {})
    )
    demos = tc.demos or TrainLayout(out).demos
    want = tc.num_demos or (b.sft_demos if spec.sft_budget else b.stage1_demos)
    if (
        not os.path.exists(os.path.join(demos, "meta.json"))
        or read_json(os.path.join(demos, "meta.json"))["episodes"] < want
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
        path = TrainLayout(out).chunk_norm_stats
        if not os.path.exists(path):
            write_json(path, chunk_frame_stats(demos, cfg))
        chunk_stats = read_json(path)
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
