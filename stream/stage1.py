"""Stage I (full-parameter flow-matching imitation on demonstrations) and policy evaluation.

- ``demo_dataset``: every decision step of every demonstration becomes one
  sample (q_t, privileged_t or the camera images, chunk a_{t:t+H}); chunks past an episode's end
  repeat its last action, as openpi pads them.
- ``train_stage1``: ``il_step`` over uniform batches, orbax checkpoints every
  ``save_every`` steps; a restarted run resumes from the newest.
- ``make_policy``: the VLA as a jittable ``(env State, rng) -> env chunk``
  (prefix encoded once, ``num_sample_steps`` Euler steps, the given LoRA),
  usable with ``envs.rollout`` for vmapped evaluation on an accelerator.
- ``evaluate_policy``: autonomous trials; success with its Wilson interval.
- ``record_videos``: every camera's frames of the first evaluation trials.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.tree_util import Partial

import envs
from acob import policy
from acob.checkpoint import restore
from acob.learner import make_learner
from acob.metrics import wilson_interval
from acob.state import Graphs, ILState
from acob.types import ILBatch
from stream.demos import action_chunks, load_demos
from stream.task_io import TaskIO

__all__ = [
    "demo_dataset",
    "random_shift",
    "action_fit",
    "restore_stage1",
    "train_stage1",
    "PolicyFn",
    "make_policy",
    "evaluate_policy",
]


def demo_dataset(
    demos_dir: str, io: TaskIO, horizon: int, max_episodes: int | None = None, stride: int | None = None
) -> dict:
    """-> {"state" [N, S], "privileged" [N, P] (raw), "actions" [N, H, D] (model space)}, and with
    ``io.use_images`` "images" [N, C, h, w, 3] uint8 (the env's cameras, in its order).

    Samples start at the demonstrations' decision steps only (every ``stride`` control steps,
    default the env's executed steps H_e), where the policy is queried: a chunk that started
    between two decisions would teach a target that depends on t mod H_e, which nothing the
    policy observes encodes."""
    eps = load_demos(demos_dir)
    eps = [e for e in eps if float(e["success"]) > 0] or eps
    if max_episodes is not None:
        eps = eps[:max_episodes]
    if not eps:
        raise ValueError(f"no demonstrations in {demos_dir}")
    stride = int(stride or io.env.executed_steps)
    if stride < 1:
        raise ValueError(f"stride must be positive, got {stride}")
    cols = {"state": [], "privileged": [], "actions": []}
    images = []
    for e in eps:
        n = len(e["actions"])
        t = np.arange(0, n, stride)
        chunks, _ = action_chunks(e["actions"], horizon)
        cols["state"].append(e["state"][t])
        cols["privileged"].append(e["privileged"][t])
        cols["actions"].append(np.asarray(io.to_model(chunks[t])))
        if io.use_images:
            images.append(io.episode_images(e, t))
    out = {k: np.concatenate(v).astype(np.float32) for k, v in cols.items()}
    if io.use_images:
        out["images"] = np.concatenate(images)
        size = io.cfg.image_size
        if out["images"].shape[2:4] != (size, size):
            raise ValueError(
                f"demonstration images are {out['images'].shape[2:4]}, the model takes "
                f"{size}x{size}; record them at the model's image size"
            )
    out["episodes"] = len(eps)
    return out


def random_shift(images: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """Random-shift augmentation (DrQ; robomimic's and Diffusion Policy's random crop): every
    image of ``images`` [B, C, h, w, 3] padded by ``pad`` edge pixels and cropped back to h x w at
    an independent random offset in [0, 2 pad]. With 80 demonstrations a vision tower trained
    from scratch otherwise fits each episode's exact pixels; shifts of a few pixels keep what
    locates the object (its place relative to the fingertips and the target) and vary the rest."""
    if pad < 0:
        raise ValueError(f"random_shift: pad must be >= 0, got {pad}")
    if pad == 0:
        return images
    b, c, h, w, _ = images.shape
    padded = np.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    dy, dx = rng.integers(0, 2 * pad + 1, (2, b, c))
    rows = dy[..., None] + np.arange(h)  # [B, C, h]
    cols = dx[..., None] + np.arange(w)  # [B, C, w]
    bi, ci = np.arange(b)[:, None, None, None], np.arange(c)[None, :, None, None]
    return padded[bi, ci, rows[..., :, None], cols[..., None, :]]


def _manager(path: str, save_every: int) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(path), options=ocp.CheckpointManagerOptions(max_to_keep=2, save_interval_steps=save_every)
    )


def restore_stage1(ckpt_dir: str, il: ILState) -> ILState:
    """The newest Stage-I checkpoint in ``ckpt_dir`` (into the structure of ``il``)."""
    mgr = _manager(ckpt_dir, 1)
    latest = mgr.latest_step()
    if latest is None:
        raise FileNotFoundError(f"no Stage-I checkpoint in {ckpt_dir}")
    il = restore(mgr, latest, il, ckpt_dir)
    mgr.close()
    return il


def train_stage1(
    graphs: Graphs,
    il: ILState,
    acob,
    data: dict,
    io: TaskIO,
    *,
    steps: int,
    batch: int,
    ckpt_dir: str,
    seed: int = 0,
    save_every: int = 500,
    on_metrics=None,
    progress=None,
    image_shift: int = 0,
) -> ILState:
    """Runs Stage I to ``steps`` total updates (resuming from ``ckpt_dir``); returns the trained state.

    ``image_shift``: pixels of random-shift augmentation (``random_shift``) on every training
    image; 0 trains on the recorded frames."""
    if batch < 1:
        raise ValueError(f"batch must be positive, got {batch}")
    if image_shift < 0:
        raise ValueError(f"image_shift must be >= 0, got {image_shift}")
    mgr = _manager(ckpt_dir, save_every)
    latest = mgr.latest_step()
    if latest is not None:
        il = restore(mgr, latest, il, ckpt_dir)
    learner = make_learner(graphs, acob)
    n = len(data["actions"])
    rng = np.random.default_rng(seed + int(il.step))
    key = jax.random.key(seed)
    step = int(il.step)
    every = max(1, min(50, steps // 10))
    while step < steps:
        idx = rng.integers(0, n, batch)
        images = random_shift(data["images"][idx], image_shift, rng) if "images" in data else None
        b = ILBatch(
            obs=io.obs_from(data["state"][idx], data["privileged"][idx], images),
            actions=jnp.asarray(data["actions"][idx]),
        )
        il, m = learner.il_step(il, b, jax.random.fold_in(key, step))
        step += 1
        if step % every == 0 or step == steps:
            m = jax.device_get(m)
            if not np.isfinite(m["il_loss"]):
                raise FloatingPointError(f"Stage-I loss is {m['il_loss']} at step {step}")
            if on_metrics is not None:
                on_metrics(step, m)
            if progress is not None:
                progress.update(step, f"loss {float(m['il_loss']):.4f}")
        mgr.save(step, args=ocp.args.StandardSave(il))
    mgr.wait_until_finished()
    if mgr.latest_step() != step:
        mgr.save(step, args=ocp.args.StandardSave(il), force=True)
    mgr.wait_until_finished()
    mgr.close()
    return il


def action_fit(
    graphs: Graphs, il: ILState, io: TaskIO, data: dict, *, max_samples: int = 512, seed: int = 0, batch: int = 128
) -> dict:
    """How well the Stage-I policy reproduces the demonstrations' chunks (model space).

    Samples each chunk with the policy (prefix once, Euler steps, fresh noise) and compares it
    with the label: per action dimension the MSE, the MSE of predicting the dataset mean, and
    R^2 = 1 - MSE / MSE_mean. Returns lists over dims plus the first executed action's figures,
    and ``rel_rmse_executed``: over the H_e steps a decision executes and every dim, the RMSE
    against the labels relative to that of predicting the mean (the horizon study's figure).
    """
    n = min(len(data["actions"]), max_samples)
    rows = np.random.default_rng(seed).choice(len(data["actions"]), n, replace=False)

    @jax.jit
    def predict(params, lora, obs, rng):
        return policy.act(graphs, params, lora, obs, rng).actions

    preds = []
    for i in range(0, n, batch):
        r = rows[i : i + batch]
        obs = io.obs_from(data["state"][r], data["privileged"][r], data["images"][r] if "images" in data else None)
        preds.append(np.asarray(predict(il.params, il.lora["expert"], obs, jax.random.key(seed + i))))
    pred, target = np.concatenate(preds), np.asarray(data["actions"][rows])
    mean = np.asarray(data["actions"]).reshape(-1, target.shape[-1]).mean(0)
    mse = ((pred - target) ** 2).mean((0, 1))
    mse_mean = ((target - mean) ** 2).mean((0, 1))
    first = ((pred[:, 0] - target[:, 0]) ** 2).mean(0)
    first_mean = ((target[:, 0] - mean) ** 2).mean(0)
    he = int(io.env.executed_steps)
    rel_exec = float(
        np.sqrt(((pred[:, :he] - target[:, :he]) ** 2).mean() / max(((target[:, :he] - mean) ** 2).mean(), 1e-12))
    )

    def r2(a, b):
        return (1.0 - a / np.maximum(b, 1e-12)).tolist()

    return {
        "samples": int(n),
        "mse": mse.tolist(),
        "mse_predict_mean": mse_mean.tolist(),
        "r2": r2(mse, mse_mean),
        "r2_first_step": r2(first, first_mean),
        "chunk_mse": float(mse.mean()),
        "chunk_mse_predict_mean": float(mse_mean.mean()),
        "executed_steps": he,
        "rel_rmse_executed": rel_exec,
    }


class PolicyFn:
    """Static part of a policy Partial: hashable by identity, so one compile serves every LoRA."""

    def __init__(self, graphs: Graphs, io: TaskIO):
        self.graphs, self.io = graphs, io
        # Equal configs and statistics give the same program: policies built separately (Stage-I
        # evaluation, final evaluation) then share one compile.
        stats = np.concatenate(
            [np.asarray(x).ravel() for x in (io.a_lo, io.a_span, io.s_lo, io.s_span, io.p_mean, io.p_std)]
        )
        self._key = (graphs.model, graphs.feature_dim, id(io.env), io.use_images, io.action_power, stats.tobytes())

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, PolicyFn) and other._key == self._key

    def __call__(self, prefix, expert, lora, state, rng):
        a = policy.act(self.graphs, {"prefix": prefix, "expert": expert}, lora, self.io.obs(state), rng).actions
        return self.io.to_env(a[0])


def make_policy(fn: PolicyFn | None, graphs: Graphs, io: TaskIO, params, lora) -> Partial:
    """``(State, rng) -> chunk [H, A]`` of the VLA with expert LoRA ``lora``; pass ``fn`` to share compiles."""
    fn = fn or PolicyFn(graphs, io)
    return Partial(fn, params["prefix"], params["expert"], lora)


def evaluate_policy(
    env,
    policy,
    trials: int,
    seed: int = 0,
    executed_steps: int = 3,
    control_hz: float = 15.0,
    num_robots: int | None = None,
) -> dict:
    """Autonomous trials (no operator): success rate, Wilson 95% interval, mean successful-trial time.
    ``num_robots``: trials side by side (envs.rollout's batch); a trial's reset and noise depend on
    its index only."""
    if trials < 1:
        raise ValueError(f"trials must be positive, got {trials}")
    out = jax.tree.map(
        np.asarray,
        envs.rollout(
            env, policy, jax.random.key(seed), num_envs=trials, executed_steps=executed_steps, batch=num_robots
        ),
    )
    success = out["success"] > 0
    k = int(success.sum())
    lo, hi = wilson_interval(k, trials)
    times = out["decision_steps"][success] * executed_steps / control_hz
    return {
        "trials": trials,
        "successes": k,
        "autonomous_success_rate": k / trials,
        "wilson_low": lo,
        "executed_steps": int(executed_steps),
        "wilson_high": hi,
        "mean_success_time_s": float(times.mean()) if k else float("nan"),
        "success": success.astype(int).tolist(),
        "decision_steps": out["decision_steps"].astype(int).tolist(),
        # Each trial's task metrics at its end (phase reached, depth, lateral error, failure
        # flags): what a failed trial got wrong.
        "final_metrics": {k: np.round(np.asarray(v, np.float64), 6).tolist() for k, v in out["metrics"].items()},
    }


def record_videos(env, policy, n: int, seed: int, out_dir: str) -> list[str]:
    """Every camera's frames of ``n`` trials from the resets of ``evaluate_policy(.., seed=seed)``'s
    first ``n`` (the policy's noise is drawn per decision with fold_in, not as the rollout draws it),
    saved under ``out_dir`` as uint8 npz (one per trial, one array per camera); -> their paths."""
    os.makedirs(out_dir, exist_ok=True)
    keys = jax.random.split(jax.random.key(seed), n)
    act = jax.jit(lambda s, k: policy(s, k))
    step = env.jit_step
    paths = []
    for i, key in enumerate(keys):
        k_reset, k_pol = jax.random.split(key)
        s = env.jit_reset(k_reset)
        frames = {c: [im] for c, im in env.render(s.data).items()}
        for t in range(env.max_decisions):
            for a in np.asarray(act(s, jax.random.fold_in(k_pol, t)))[: env.executed_steps]:
                s = step(s, a)
                for c, im in env.render(s.data).items():
                    frames[c].append(im)
            if float(s.done) > 0:
                break
        path = os.path.join(out_dir, f"trial_{i:03d}.npz")
        np.savez_compressed(path, **{c: np.stack(v) for c, v in frames.items()})
        paths.append(path)
    return paths
