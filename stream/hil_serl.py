"""The hil_serl baseline's online stage: HIL-SERL's SAC agent (acob.sac) acting one control step at
a time with the same simulated operator, robot-minute budget and evaluation as every method.

Each control step the policy proposes one action; the operator (envs.operator, its stall and
hold counts scaled from decisions to control steps) may take over, and the executed step is
stored. The demonstration buffer holds the demonstrations and every intervened step; replay
holds every step (HIL-SERL adds interventions to both). Each CTA cycle samples half of its
batch from each. Updates are paced as the stream's are: ``updates_per_robot_s`` cycles per
second of robot time, made before the next step (lockstep), so results do not depend on the
machine.

Resumable: each finished episode is committed as ``stream/episodes/ep_*.npz`` (its raw
observations, model-space actions, rewards, intervention flags), the SAC state is
checkpointed after it, and a restart rebuilds both buffers from the committed episodes.
"""

from __future__ import annotations

import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.tree_util import Partial

import envs
from acob.checkpoint import restore
from acob.sac import SACConfig, init_sac, make_sac_learner
from acob.types import StepBatch
from stream.buffers import ExperienceLog
from stream.demos import load_demos
from stream.task_io import OperatorAdapter

__all__ = ["single_step_env", "StepBuffer", "run_hil_serl", "sac_policy", "make_eval_policy"]


def single_step_env(task: str, env_overrides: dict, **render_kw):
    """The task with one control step per decision and the task's time limit in control steps."""
    d = envs.default_config(task)
    he = env_overrides.get("executed_steps", d.executed_steps)
    steps = env_overrides.get("max_decisions", d.max_decisions) * he
    return envs.make(task, **{**env_overrides, "executed_steps": 1, "max_decisions": steps}, **render_kw)


class StepBuffer:
    """Single-step transitions over raw observations (q, privileged, camera images as uint8)."""

    def __init__(self):
        self.obs: dict[str, list] = {}
        self.idx, self.next_idx, self.action, self.reward, self.done = [], [], [], [], []
        self._n_obs = 0

    def __len__(self) -> int:
        return len(self.idx)

    def add_episode(self, obs: dict, actions, rewards, done, keep=None) -> None:
        """obs: arrays [T+1, ...]; actions [T, A] model space; rewards, done [T]; keep [T] bool
        (which steps enter this buffer; None: all)."""
        t = len(actions)
        keep = np.ones(t, bool) if keep is None else np.asarray(keep, bool)
        if not keep.any():
            return
        for k, v in obs.items():
            self.obs.setdefault(k, []).append(np.asarray(v))
        base = self._n_obs
        self._n_obs += t + 1
        sel = np.flatnonzero(keep)
        self.idx.extend(base + sel)
        self.next_idx.extend(base + sel + 1)
        self.action.extend(np.asarray(actions, np.float32)[sel])
        self.reward.extend(np.asarray(rewards, np.float32)[sel])
        self.done.extend(np.asarray(done, np.float32)[sel])
        self._cat = None

    def sample(self, rng: np.random.Generator, n: int) -> dict:
        if self._cat is None:
            self._cat = (
                {k: np.concatenate(v) for k, v in self.obs.items()},
                np.asarray(self.idx),
                np.asarray(self.next_idx),
                np.stack(self.action),
                np.asarray(self.reward),
                np.asarray(self.done),
            )
        obs, idx, nxt, act, rew, done = self._cat
        i = rng.integers(0, len(idx), n)
        return {
            "obs": {k: v[idx[i]] for k, v in obs.items()},
            "next": {k: v[nxt[i]] for k, v in obs.items()},
            "action": act[i],
            "reward": rew[i],
            "done": done[i],
        }


def _raw_obs(state, use_images: bool) -> dict:
    out = {"q": np.asarray(state.obs["state"]), "privileged": np.asarray(state.obs["privileged"])}
    if use_images:
        out["images"] = np.asarray(state.obs["images"])
    return out


def _batch(io, demo: StepBuffer, replay: StepBuffer, rng, batch: int) -> StepBatch:
    parts = [demo.sample(rng, batch // 2), replay.sample(rng, batch - batch // 2)]

    def cat(k):
        return np.concatenate([p[k] for p in parts])

    def obs(key):
        names = [n for n in ("q", "privileged", "images") if n in parts[0][key]]
        return io.obs_from(*[np.concatenate([p[key][n] for p in parts]) for n in names])

    return StepBatch(
        obs=obs("obs"),
        action=jnp.asarray(cat("action")),
        reward=jnp.asarray(cat("reward")),
        next_obs=obs("next"),
        done=jnp.asarray(cat("done")),
        mask=jnp.ones((batch,), jnp.float32),
    )


def sac_policy(act, io, sac_state, state, rng):
    """``(env State, rng) -> [1, A]`` env-unit action, deterministic (HIL-SERL evaluates the mean)."""
    return io.to_env(act(sac_state, io.obs(state), rng, deterministic=True))[:1]


def _demo_episodes(demos_dir: str, io, use_images: bool):
    for e in load_demos(demos_dir):
        n = len(e["actions"])
        obs = {"q": e["state"], "privileged": e["privileged"]}
        if use_images:
            obs["images"] = io.episode_images(e, np.arange(n + 1))
        rewards = np.zeros(n, np.float32)
        rewards[-1] = float(e["success"])
        done = np.zeros(n, np.float32)
        done[-1] = 1.0
        yield obs, np.asarray(io.to_model(e["actions"][:, None]))[:, 0], rewards, done


def run_hil_serl(
    stream_dir: str,
    *,
    task: str,
    env_overrides: dict,
    io,
    demos_dir: str,
    robot_minutes: float,
    updates_per_robot_s: float,
    use_images: bool = False,
    sac: SACConfig = SACConfig(),
    seed: int = 0,
    operator_takeover: str = "deviation",
    on_episode=None,
    log=print,
):
    """Runs (or resumes) the online stage in ``stream_dir``; returns (env, act, final SAC state).
    ``operator_takeover``: the simulated operator's take-over rule (envs.operator.TAKEOVER_RULES)."""
    env = single_step_env(
        task, env_overrides, **({"render": True, "image_size": io.cfg.image_size} if use_images else {})
    )
    scale = env_overrides.get("executed_steps", envs.default_config(task).executed_steps)  # operator counts, in steps
    operator = OperatorAdapter(
        env, 1, stall_decisions=8 * scale, min_hold=2 * scale, max_hold=40 * scale, takeover=operator_takeover
    )
    example = io.obs(env.jit_reset(jax.random.key(0)))
    graphs, state = init_sac(sac, example, env.action_size, jax.random.key(seed + 1))
    learner = make_sac_learner(graphs)
    demo, replay = StepBuffer(), StepBuffer()
    for obs, actions, rewards, done in _demo_episodes(demos_dir, io, use_images):
        demo.add_episode(obs, actions, rewards, done)
    exp_log = ExperienceLog(stream_dir)
    robot_steps = 0
    for _, ep in exp_log.new_episodes():  # a restart: both buffers from the committed episodes
        obs = {k[4:]: ep[k] for k in ep if k.startswith("obs_")}
        replay.add_episode(obs, ep["a_exec"], ep["rewards"][:, 0], ep["done"])
        demo.add_episode(obs, ep["a_exec"], ep["rewards"][:, 0], ep["done"], keep=ep["intervened"] > 0)
        robot_steps += len(ep["a_exec"])
    mgr = ocp.CheckpointManager(
        os.path.abspath(os.path.join(stream_dir, "checkpoints")), options=ocp.CheckpointManagerOptions(max_to_keep=2)
    )
    if mgr.latest_step() is not None:
        state = restore(mgr, mgr.latest_step(), state, os.path.join(stream_dir, "checkpoints"))
    updates = int(state.step)
    key, np_rng = jax.random.key(seed), np.random.default_rng(seed + updates)
    budget = robot_minutes * 60.0 * 15.0  # control steps

    def catch_up(state, updates):
        """The CTA cycles the committed robot time allows (once replay holds a step)."""
        target = math.ceil(updates_per_robot_s * robot_steps / 15.0 - 1e-9)
        while len(replay) and updates < target:
            draws = [_batch(io, demo, replay, np_rng, sac.batch) for _ in range(sac.critic_updates)]
            batches = jax.tree.map(lambda *x: jnp.stack(x), *draws)  # a fresh batch per update, as SERL's
            state, _ = learner.cta_cycle(state, batches, jax.random.fold_in(key, 10**9 + updates))
            updates += 1
        return state, updates

    e = exp_log.next_index()
    try:
        while robot_steps < budget:
            s = env.jit_reset(jax.random.fold_in(key, e))
            operator.reset()
            obs_l, act_l, rew_l, done_l, intv_l = [_raw_obs(s, use_images)], [], [], [], []
            for t in range(env.max_decisions):
                k = jax.random.fold_in(key, e * 1_000_003 + t)
                a = np.asarray(learner.act(state, io.obs(s), k))
                intervened, cmd = operator(s, np.asarray(io.to_env(a[:, None]))[0], np_rng)
                cmd = np.asarray(cmd, np.float32)
                if not np.all(np.isfinite(cmd)):
                    raise FloatingPointError(f"hil_serl: non-finite command at episode {e}, step {t}")
                s = env.jit_step(s, jnp.asarray(cmd[0]))
                obs_l.append(_raw_obs(s, use_images))
                act_l.append(np.asarray(io.to_model(cmd[:1]))[0])
                rew_l.append(float(s.reward))
                done_l.append(float(s.done))
                intv_l.append(float(intervened))
                robot_steps += 1
                state, updates = catch_up(state, updates)  # lockstep: before the next step
                if bool(s.done):
                    break
            obs = {k: np.stack([o[k] for o in obs_l]) for k in obs_l[0]}
            acts, rews, dones, intv = (np.asarray(x, np.float32) for x in (act_l, rew_l, done_l, intv_l))
            t = len(acts)
            exp_log.write(
                {
                    **{f"obs_{k}": v for k, v in obs.items()},
                    "a_exec": acts,
                    "rewards": rews[:, None],
                    "done": dones,
                    "intervened": intv,
                    "n_exec": np.ones(t, np.float32),
                    "success": np.full(t, float(s.success), np.float32),
                }
            )
            replay.add_episode(obs, acts, rews, dones)
            demo.add_episode(obs, acts, rews, dones, keep=intv > 0)
            state, updates = catch_up(state, updates)  # the first episode's, made once replay has data
            mgr.save(updates, args=ocp.args.StandardSave(state), force=True)
            log(
                f"hil_serl: episode {e} success={bool(s.success)} steps={t} interventions={int(intv.sum())} "
                f"updates={updates}"
            )
            if on_episode is not None:
                on_episode({"episode": e, "success": bool(s.success)})
            e += 1
    finally:
        mgr.wait_until_finished()
        mgr.close()
    return env, learner.act, state, graphs


def make_eval_policy(act, io, sac_state) -> Partial:
    """``sac_policy`` as a pytree policy for envs.rollout (the SAC state is its only leaf)."""
    return Partial(functools.partial(sac_policy, act, io), sac_state)
