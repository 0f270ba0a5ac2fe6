"""The bridge between a task env and the VLA: observations, action spaces, the actor's env.

The model sees the paper's inputs: the task instruction as tokens, the robot
state q_t (Eq. 21) quantile-normalised to [-1, 1] (pi0.5 discretises it), and
either the task's privileged vector (standardised; the fast default) or the
rendered cameras (``use_images``: the env's wrist and external cameras, uint8
mapped to [-1, 1], in the model's first camera slots; unused slots are masked,
as pi0.5 masks an absent camera). Its actions live in the normalised space of the Stage-I
demonstrations: ``to_env`` maps a model chunk to step-wise deltas u_t in env
units and clips it to [-1, 1] first, so no model output can command more
than the demonstrations' range plus a 5% margin; ``to_model`` maps executed (operator)
chunks back for the learner. Everything in TaskIO is jnp and jittable.

``task_env`` builds what the actor needs (``stream.actor_loop.ActorEnv``) for a run of a registered task;
``stream.launch`` calls it by its registered name, never by an import path from a run file.
"""

from __future__ import annotations

import copy
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

import envs
from acob import policy, progress
from acob.atomic import atomic_write
from acob.config import ModelConfig
from acob.critic import clip_chunk
from acob.normalize import NormStats, load_stats
from acob.tokenizer import ByteTokenizer
from acob.types import Observation
from stream.actor_loop import ActorEnv
from stream.buffers import EpisodeSteps, ExperienceLog, commit_episode, open_writer
from stream.demos import action_chunks, load_demos
from stream.layout import RunLayout

__all__ = [
    "fit_progress_model",
    "ACTION_FRAMES",
    "CORRECTION_LABELS",
    "TaskIO",
    "chunk_frame_stats",
    "instruction_tokens",
    "model_overrides",
    "autonomous",
    "OperatorAdapter",
    "task_env",
    "preload_demos",
    "preloaded_episodes",
    "ACTION_MARGIN",
    "MIN_SPAN",
    "PRIV_MIN_STD",
]


def instruction_tokens(env) -> int:
    """Token count of the task's instruction (BOS + UTF-8 bytes + EOS)."""
    return len(env.instruction.strip().encode("utf-8")) + 2


def model_overrides(env, cfg: ModelConfig | None = None, use_images: bool = False) -> dict:
    """ModelConfig fields a task fixes: state, privileged and action sizes, the critic's and the
    reference loss's action projections (P_c: the executed steps of a chunk, every dim the
    platform commands; P_b: the arm dims, the end effector excluded), and a prompt that fits.

    Given the preset ``cfg``, its text length grows to the instruction's if that is longer
    (an instruction is never cut: a truncated one is a different task); with ``use_images``
    its camera slots grow to the platform's cameras if it has more (the dual-arm platform's
    three on a two-slot preset).
    """
    body = tuple(i for sl in env.action_slices() for i in range(sl.start, sl.start + 6))
    out = {
        "state_dim": int(env.state_size),
        "privileged_dim": int(env.privileged_size),
        "action_dim": int(env.action_size),
        "critic_action_dims": None,
        "body_action_dims": body,
        "critic_action_steps": int(env.executed_steps),
    }
    if cfg is not None and cfg.max_text_tokens < instruction_tokens(env):
        out["max_text_tokens"] = instruction_tokens(env)
    if cfg is not None and use_images and cfg.num_cameras < len(env.scene.cameras):
        out["num_cameras"] = len(env.scene.cameras)
    return out


# A dimension the demonstrations never vary (a gripper held closed) still gets a finite scale:
# the operator may command it, and its normalised value must stay bounded.
MIN_SPAN = 1e-3
# Actions map the demonstrations' [min, max], widened by this share of the range on each side, to
# [-1, 1]: the policy can command every action the expert gave (a 1-99% quantile range would cap
# the fastest moves) and a little more, never far beyond.
ACTION_MARGIN = 0.05
# A privileged dimension with less spread than this over the demonstrations (an upright part's
# tilt quaternion) is centred but not scaled: dividing by its tiny spread would turn a harmless
# perturbation into a large input the model never saw.
PRIV_MIN_STD = 1e-3


def _quantile_map(stats: NormStats):
    lo = jnp.asarray(stats.q01, jnp.float32)
    span = jnp.maximum(jnp.asarray(stats.q99, jnp.float32) - lo, MIN_SPAN)
    return lo, span


def _range_map(lo, hi):
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    pad = ACTION_MARGIN * (hi - lo)
    return lo - pad, jnp.maximum(hi - lo + 2 * pad, MIN_SPAN)


def _action_map(stats: NormStats):
    if stats.min is None or stats.max is None:  # statistics written before min/max existed
        return _quantile_map(stats)
    return _range_map(stats.min, stats.max)


ACTION_FRAMES = ("step", "chunk")
# What behaviour cloning imitates where the simulated operator corrected (OperatorAdapter):
# "intent", the chunk it meant (the task's scripted expert, the source of the demonstrations'
# clean labels), or "executed", its interface's commands (the keyboard's coarse and fine
# increments, as a real operator's corrections are stored). The critic scores what was executed
# either way. Measured (docs/results.md): a stopper run's keyboard corrections near the neck
# moved 0.25 mm a step where its demonstrations moved 1.25, and Stage II learned to hover there.
CORRECTION_LABELS = ("intent", "executed")


def _to_chunk_frame(a, delta_dims):
    """Step-wise chunk [..., H, D] -> the chunk frame: the ``delta_dims`` summed from the chunk's start."""
    return jnp.where(delta_dims, jnp.cumsum(a, axis=-2), a)


def chunk_frame_stats(demos_dir: str, cfg: ModelConfig) -> dict:
    """{"min", "max"} [H, D] of the demonstrations' chunks in the chunk frame (``TaskIO``'s
    ``action_frame="chunk"``): every chunk a_{t:t+H} with its arm deltas summed from its start."""
    delta = jnp.asarray(cfg.body_dims_mask())
    lo = hi = None
    for e in load_demos(demos_dir):
        c, _ = action_chunks(np.asarray(e["actions"], np.float32), cfg.horizon)
        c = np.asarray(_to_chunk_frame(jnp.asarray(c), delta))
        lo = c.min(0) if lo is None else np.minimum(lo, c.min(0))
        hi = c.max(0) if hi is None else np.maximum(hi, c.max(0))
    if lo is None:
        raise ValueError(f"{demos_dir}: no demonstrations to take chunk-frame statistics from")
    return {"min": lo.tolist(), "max": hi.tolist()}


class TaskIO:
    """Observation and action maps of one task for one model config (jnp, jittable).

    ``action_frame``: "step" (the model's chunk is the env's step-wise deltas) or "chunk" (each
    arm delta of the chunk is relative to the chunk's start, the sum of the steps before it;
    the gripper stays absolute), normalised by ``chunk_stats`` (``chunk_frame_stats``). The
    env still receives step-wise deltas: ``to_env`` differences the chunk and clips each step
    to the demonstrations' step range.

    ``action_power`` p (step frame): 1 maps each dim's range linearly onto [-1, 1]; p < 1 maps
    an arm dim's step delta a to sign(u)|u|^p with u = a / s (s: the larger side of its range)
    and keeps the gripper linear. A precise task's last millimetres are steps a hundredth of the
    range: linearly they sit within the flow policy's fitting error of zero (measured on the
    stopper's insertion phase: 0.15-0.22 mm error against 0.11-0.14 mm labels), while the power
    map spreads them over a tenth of the model's range and compresses the coarse moves instead.
    """

    def __init__(
        self,
        env,
        cfg: ModelConfig,
        stats: dict[str, NormStats],
        use_images: bool = False,
        action_frame: str = "step",
        chunk_stats: dict | None = None,
        action_power: float = 1.0,
    ):
        want = model_overrides(env)
        got = {k: getattr(cfg, k) for k in want}
        if cfg.max_text_tokens < instruction_tokens(env):
            raise ValueError(
                f"max_text_tokens={cfg.max_text_tokens} cannot hold the {instruction_tokens(env)}-token "
                f"instruction of {env.name!r}; build the config with model_overrides(env, preset)"
            )
        if got != want:
            raise ValueError(
                f"model config {got} does not match task {env.name!r} {want}; "
                f"build it with stream.task_io.model_overrides(env)"
            )
        for key in ("actions", "state", "privileged"):
            if key not in stats:
                raise KeyError(f"norm stats lack {key!r}; have {sorted(stats)}")
        self.use_images = bool(use_images)
        if self.use_images:
            cams = len(env.scene.cameras)
            if not env.render_images or env.image_size != cfg.image_size:
                raise ValueError(
                    f"image observations need the env built with render=True, "
                    f"image_size={cfg.image_size} (got render={env.render_images}, "
                    f"image_size={env.image_size})"
                )
            if cams > cfg.num_cameras:
                raise ValueError(
                    f"{env.name!r} has {cams} cameras but the model {cfg.num_cameras} slots; "
                    f"build the config with model_overrides(env, preset, use_images=True)"
                )
            self.cameras = cams
            self.image_mask = np.arange(cfg.num_cameras) < cams
        self.env, self.cfg = env, cfg
        ids, mask = ByteTokenizer(cfg.max_text_tokens).encode(env.instruction)
        self.tokens, self.token_mask = jnp.asarray(ids)[None], jnp.asarray(mask)[None]
        self.a_lo, self.a_span = _action_map(stats["actions"])
        if action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {ACTION_FRAMES}, got {action_frame!r}")
        if (action_frame == "chunk") != (chunk_stats is not None):
            raise ValueError("chunk_stats (stream.task_io.chunk_frame_stats) go with action_frame='chunk' only")
        self.action_frame = action_frame
        self.delta_dims = jnp.asarray(cfg.body_dims_mask())
        if not 0.0 < float(action_power) <= 1.0:
            raise ValueError(f"action_power must be in (0, 1], got {action_power}")
        if action_power != 1.0 and action_frame != "step":
            raise ValueError("action_power != 1 goes with action_frame='step' only")
        self.action_power = float(action_power)
        # The power map's scale per arm dim: the larger side of the demonstrations' range, so that
        # zero motion is model zero and the whole range fits in [-1, 1].
        self.a_scale = jnp.maximum(jnp.abs(self.a_lo), jnp.abs(self.a_lo + self.a_span))
        if chunk_stats is not None:
            self.c_lo, self.c_span = _range_map(chunk_stats["min"], chunk_stats["max"])
            if self.c_lo.shape != (cfg.horizon, cfg.action_dim):
                raise ValueError(
                    f"chunk_stats are {self.c_lo.shape}, the model's chunk is {(cfg.horizon, cfg.action_dim)}"
                )
        self.s_lo, self.s_span = _quantile_map(stats["state"])
        self.p_mean = jnp.asarray(stats["privileged"].mean, jnp.float32)
        std = jnp.asarray(stats["privileged"].std, jnp.float32)
        self.p_std = jnp.where(std < PRIV_MIN_STD, 1.0, std)

    def state_to_model(self, q):
        return jnp.clip((q - self.s_lo) / self.s_span * 2.0 - 1.0, -1.0, 1.0)

    def privileged_to_model(self, p):
        # Standardised, and bounded so an object far outside the demonstrations cannot blow up.
        return jnp.clip((p - self.p_mean) / self.p_std, -5.0, 5.0)

    def images_to_model(self, images):
        """uint8 [B, C_env, H, W, 3] -> float [B, C_model, H, W, 3] in [-1, 1], empty slots zero."""
        cfg = self.cfg
        x = jnp.asarray(images)
        want = (self.cameras, cfg.image_size, cfg.image_size, 3)
        if x.ndim != 5 or tuple(x.shape[1:]) != want:
            raise ValueError(f"images must be [B, {', '.join(map(str, want))}] uint8, got {x.shape}")
        x = x.astype(jnp.float32) / 127.5 - 1.0
        pad = cfg.num_cameras - x.shape[1]
        return jnp.pad(x, ((0, 0), (0, pad), (0, 0), (0, 0), (0, 0))) if pad else x

    def episode_images(self, ep: dict, idx) -> np.ndarray:
        """uint8 [len(idx), C_env, h, w, 3]: a recorded episode's camera frames (stream/demos.py
        keys ``images/<camera>``) at steps ``idx``, in the env's camera order."""
        cams = self.env.scene.cameras
        missing = [c for c in cams if f"images/{c}" not in ep]
        if missing:
            raise KeyError(
                f"the demonstrations have no images for cameras {missing}; record them with "
                f"rendering on (collect_demos(..., render=True))"
            )
        return np.stack([ep[f"images/{c}"][idx] for c in cams], axis=1)

    def obs(self, state) -> Observation:
        """Model observation (batch of one) of an env State."""
        return self.obs_from(state.obs["state"], state.obs["privileged"], state.obs.get("images"))

    def obs_from(self, q, privileged, images=None) -> Observation:
        """Model observation from raw q_t [..., S], privileged [..., P] and, with ``use_images``, the
        rendered cameras [..., C, H, W, 3] uint8 (any batch shape -> [B, ...])."""
        q = jnp.asarray(q, jnp.float32).reshape(-1, self.cfg.state_dim)
        b = q.shape[0]
        out = Observation(
            tokens=jnp.repeat(self.tokens, b, 0),
            token_mask=jnp.repeat(self.token_mask, b, 0),
            state=self.state_to_model(q),
        )
        if self.use_images:
            if images is None:
                raise KeyError(
                    "this TaskIO takes image observations, and none were given (an env built without render=True?)"
                )
            images = jnp.asarray(images)
            return out.replace(
                images=self.images_to_model(images.reshape((b,) + images.shape[-4:])),
                image_mask=jnp.broadcast_to(self.image_mask, (b, self.cfg.num_cameras)),
            )
        p = jnp.asarray(privileged, jnp.float32).reshape(-1, self.cfg.privileged_dim)
        return out.replace(privileged=self.privileged_to_model(p))

    def to_env(self, a_model):
        """Model chunk [..., H, D] in [-1, 1] -> env actions u_t (clipped to the demonstrations' range)."""
        a = jnp.clip(jnp.asarray(a_model, jnp.float32), -1.0, 1.0)
        if self.action_frame == "step":
            lin = (a + 1.0) * 0.5 * self.a_span + self.a_lo
            if self.action_power == 1.0:
                return lin
            arm = self.a_scale * jnp.sign(a) * jnp.abs(a) ** (1.0 / self.action_power)
            return jnp.where(self.delta_dims, jnp.clip(arm, self.a_lo, self.a_lo + self.a_span), lin)
        c = (a + 1.0) * 0.5 * self.c_span + self.c_lo
        prev = jnp.concatenate([jnp.zeros_like(c[..., :1, :]), c[..., :-1, :]], axis=-2)
        steps = jnp.where(self.delta_dims, c - prev, c)
        return jnp.clip(steps, self.a_lo, self.a_lo + self.a_span)

    def to_model(self, a_env):
        """Env chunk [..., H, D] (step-wise) -> the model's chunk in [-1, 1] (in its action frame)."""
        a = jnp.asarray(a_env, jnp.float32)
        if self.action_frame == "step":
            lin = (a - self.a_lo) / self.a_span * 2.0 - 1.0
            if self.action_power == 1.0:
                return lin
            u = jnp.clip(a / self.a_scale, -1.0, 1.0)
            return jnp.where(self.delta_dims, jnp.sign(u) * jnp.abs(u) ** self.action_power, lin)
        return (_to_chunk_frame(a, self.delta_dims) - self.c_lo) / self.c_span * 2.0 - 1.0


def autonomous(state, proposal, rng):
    """The 'operator' of evaluation trials: never intervenes."""
    return False, proposal


class OperatorAdapter:
    """SimulatedOperator in the actor's calling convention, reset at every episode start."""

    def __init__(self, env, executed_steps: int, label: str = "intent", **operator_kw):
        from envs.operator import SimulatedOperator

        if label not in CORRECTION_LABELS:
            raise ValueError(f"correction label must be one of {CORRECTION_LABELS}, got {label!r}")
        self.op = SimulatedOperator(env, executed_steps=executed_steps, **operator_kw)
        self.label, self._label = label, None

    def reset(self):
        self.op.reset()
        self._label = None

    def spawn(self) -> OperatorAdapter:
        """Another robot's adapter: a fresh operator sharing this one's compiled functions."""
        new = copy.copy(self)
        new.op = self.op.spawn()
        new._label = None
        return new

    @property
    def last_takeover(self) -> str | None:
        """Why the last call began a take-over ("tolerance", "stall"), None if it did not."""
        return self.op.last_takeover

    @property
    def last_label(self) -> np.ndarray | None:
        """What behaviour cloning imitates for the last decision where the operator was in control
        (label "intent": the intended chunk, as a demonstration is labelled), None otherwise (BC then
        imitates what was executed, the keyboard's increments)."""
        return self._label

    def __call__(self, state, proposal, rng):
        proposal = np.asarray(proposal)
        intervened, chunk = self.op(state, proposal, rng)
        h = len(proposal)
        intent = self.op.last_intent
        self._label = _fit(intent, h) if self.label == "intent" and intervened and intent is not None else None
        return bool(intervened), _fit(chunk, h)


def _fit(chunk, h: int) -> np.ndarray:
    """The operator's chunk (the expert's horizon) as the model's H steps, the last repeated."""
    chunk = np.asarray(chunk, np.float32)
    return chunk[:h] if len(chunk) >= h else np.concatenate([chunk, np.repeat(chunk[-1:], h - len(chunk), 0)])


def image_overrides(cfg, image_size: int | None) -> dict:
    """ModelConfig fields for cameras rendered at ``image_size`` instead of ``cfg.image_size``: the
    patch grows with the image, so the prefix keeps the preset's tokens per image (its cost) and
    each token sees more pixels (at the small preset, 128 px in 16 px patches: a 2.5 cm stopper
    0.7 m from the external camera covers about 5 px instead of 2-3)."""
    if image_size is None or image_size == cfg.image_size:
        return {}
    patch, rem = divmod(cfg.patch_size * image_size, cfg.image_size)
    if rem or patch < 1:
        raise ValueError(
            f"--image_size={image_size}: must be a multiple of {cfg.image_size // cfg.patch_size} "
            f"(the preset's {cfg.image_size // cfg.patch_size} patches a side)"
        )
    return {"image_size": int(image_size), "patch_size": int(patch)}


def task_env(cfg: ModelConfig, spec: dict) -> ActorEnv:
    """The actor's env for a run of one of ``envs.TASKS``; ``spec["extra"]`` names it.

    extra: ``task``, ``norm_stats`` (path to norm_stats.json), ``action_power`` (TaskIO's, default 1),
    ``operator`` (bool, default True), ``correction_label`` (OperatorAdapter's, default "executed"),
    ``operator_takeover`` (SimulatedOperator's take-over rule, default "deviation"),
    ``env_overrides`` (dict for envs.make). With the run's ``use_images`` the env renders its
    cameras at the model's image size.
    """
    x = spec["extra"]
    use_images = bool(spec.get("use_images", False))
    kw = dict(x.get("env_overrides", {}))
    if use_images:
        kw.update(render=True, image_size=cfg.image_size)
    env = envs.make(x["task"], **kw)
    io = TaskIO(
        env, cfg, load_stats(x["norm_stats"]), use_images=use_images, action_power=float(x.get("action_power", 1.0))
    )
    executed = spec["actor"]["executed_steps"]
    # The operator's commands stay in the demonstrations' per-step range, as the policy's do.
    limits = (np.asarray(io.a_lo, np.float64), np.asarray(io.a_lo + io.a_span, np.float64))
    label = x.get("correction_label", "executed")  # a run made before the field imitated the executed
    takeover = x.get("operator_takeover", "deviation")  # a run made before the field: the eager rule
    operator = (
        OperatorAdapter(env, executed, label=label, limits=limits, takeover=takeover)
        if x.get("operator", True)
        else autonomous
    )
    to_env, to_model = jax.jit(io.to_env), jax.jit(io.to_model)
    return ActorEnv(
        env=env,
        obs_fn=jax.jit(io.obs),
        operator=operator,
        to_env=lambda a: np.asarray(to_env(a)),
        to_model=lambda a: np.asarray(to_model(a)),
        stop_reason=envs.stop_reason,
    )


def preloaded_episodes(stream_dir: str) -> int:
    """How many of a run's first episodes are preloaded demonstrations (not robot time)."""
    path = RunLayout(stream_dir).preloaded
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        return int(json.load(f)["episodes"])


def preload_demos(
    stream_dir: str, demos_dir: str, cfg, acob, il, graphs, io, codec, executed_steps: int, as_corrections: bool = False
):
    """The Stage-I demonstrations enter the learner's data, their contexts encoded once by the
    frozen prefix and stored like any other episode.

    ACoB (Eq. 13: BC "over task demonstrations, successful online executions, and effective
    human corrections"): each demonstration is a successful episode whose proposal equals its
    executed action, so it is always BC-eligible (y_suc = 1) and trains the critic's TD term,
    but is no correction and never enters the ranking loss. The critic reads what was executed
    (a DART demonstration's noisy commands: ``executed`` in the demo file), BC the clean labels.
    ``as_corrections`` (conrft): every step is a correction against a zero proposal, so the demos
    fill C, as ConRFT's demo buffer.

    They are committed as the run's first episodes, in order, at the demos' decision steps;
    ``preloaded.json`` (written last) says how many, so training metrics skip them and a
    restart resumes an interrupted preload.
    """
    if os.path.exists(RunLayout(stream_dir).preloaded):
        return
    exp_log = ExperienceLog(stream_dir)
    demos = load_demos(demos_dir)
    store = open_writer(RunLayout(stream_dir).contexts, exp_log)
    encode, _, _ = policy.jit_policy(graphs)
    try:
        for e in demos[len(exp_log.indices()) :]:
            n = len(e["actions"])
            t_obs = np.arange(0, n, executed_steps)
            obs_idx = np.append(t_obs, n)
            images = io.episode_images(e, obs_idx) if io.use_images else None
            obs = io.obs_from(e["state"][obs_idx], e["privileged"][obs_idx], images)
            ctx, feat = policy.encode_padded(encode, il.params["prefix"], obs)  # one program up to 64 decisions
            # a_exec: what the robot executed (a DART demonstration's noisy commands), the critic's
            # data; a_bc: the clean labels, what BC imitates. Each chunk covers the H control steps
            # from its decision on, as the actor builds an online episode's (executed_chunks).
            idx = np.minimum(t_obs[:, None] + np.arange(cfg.horizon), n - 1)
            chunks = np.asarray(clip_chunk(io.to_model(e.get("executed", e["actions"])[idx])), np.float32)
            labels = np.asarray(clip_chunk(io.to_model(e["actions"][idx])), np.float32)
            n_exec = np.minimum(executed_steps, n - t_obs).astype(np.float32)
            rewards = np.zeros((len(t_obs), executed_steps), np.float32)
            rewards[-1, int(n_exec[-1]) - 1] = float(e["success"])
            done = np.zeros(len(t_obs), np.float32)
            done[-1] = 1.0
            steps = EpisodeSteps(
                a_exec=chunks,
                a_prop=np.zeros_like(chunks) if as_corrections else chunks,
                intervened=np.full(len(t_obs), float(as_corrections), np.float32),
                rewards=rewards,
                done=done,
                n_exec=n_exec,
                a_bc=labels,
            )
            commit_episode(
                exp_log,
                store,
                codec,
                contexts=(np.asarray(ctx.k), np.asarray(ctx.v), np.asarray(ctx.mask)),
                steps=steps,
                observations={"feat": np.asarray(feat), "state": np.asarray(obs.state)},
                success=bool(e["success"]),
                critic_dims=cfg.critic_dims(),
                critic_steps=cfg.critic_steps(),
                eps=acob.correction_eps,
            )
    finally:
        store.close()
    atomic_write(RunLayout(stream_dir).preloaded, json.dumps({"episodes": len(demos)}))


def fit_progress_model(stream_dir: str, demos_dir: str, il, graphs, io, executed_steps: int, log=print) -> dict:
    """robo_dopamine's process reward (acob.progress): progress regressed on the frozen prefix
    features of ONE demonstration (the first successful one) at its decision steps and its end,
    labelled t / (T - 1); saved to the run's ``progress_model.npz`` for the learner. Returns the
    fit's figures."""
    path = RunLayout(stream_dir).progress_model
    demos = [e for e in load_demos(demos_dir) if float(e["success"]) > 0]
    if not demos:
        raise ValueError(f"{demos_dir} holds no successful demonstration to fit a progress model on")
    e = demos[0]
    n = len(e["actions"])
    idx = np.append(np.arange(0, n, executed_steps), n)
    images = io.episode_images(e, idx) if io.use_images else None
    encode, _, _ = policy.jit_policy(graphs)
    obs = io.obs_from(e["state"][idx], e["privileged"][idx], images)
    _, feat = policy.encode_padded(encode, il.params["prefix"], obs)
    params, mse = progress.fit(np.asarray(feat))
    p = np.asarray(progress.predict(params, jnp.asarray(feat)))
    monotone = float(np.mean(np.diff(p) > 0))
    progress.save(path, params)
    log(f"progress model: one demonstration of {len(idx)} decisions, mse {mse:.4f}, rising at {monotone:.0%} of steps")
    return {"decisions": len(idx), "mse": mse, "rising": monotone}
