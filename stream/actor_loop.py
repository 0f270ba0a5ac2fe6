"""The actor process: act with the active policy, let the operator intervene, commit episodes.

``ActorCore`` is the narrow policy interface (acme's actor core): it encodes
the prefix once per decision, which yields both the proposal and the context
z_t the learner will reuse, and samples with whichever LoRA version the
subscriber made active between two inference calls. The environment is any
object with pure ``reset(rng) -> State`` / ``step(State, u) -> State`` whose
State has ``obs``, ``reward``, ``done`` and ``success``; ``obs_fn`` turns its
observation into the model's (batch of one).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from acob import policy
from acob.critic import clip_chunk
from acob.state import Graphs
from stream.buffers import TAKEOVER_REASONS, EpisodeSteps, ExperienceLog, commit_episode, open_writer
from stream.codec import ContextCodec
from stream.policy import PolicySubscriber

__all__ = ["ActorConfig", "ActorCore", "ActorEnv", "Operator", "executed_chunks", "run_actor"]

# operator(env_state, proposal [H, D] in env units, rng) -> (intervened, command chunk [H, D]).
# An operator may also expose ``last_takeover``: why its last call began a take-over (one of
# stream.buffers.TAKEOVER_REASONS), None if it did not; the actor stores it per decision. And
# ``last_label``: the chunk [H, D] (env units) that behaviour cloning imitates for its last
# decision instead of the executed commands (None: the executed ones).
Operator = Callable[[object, np.ndarray, np.random.Generator], tuple[bool, np.ndarray]]


@dataclasses.dataclass(frozen=True)
class ActorEnv:
    """What the actor acts in: a pure env, the model observation of its State (batch of one),
    the ``Operator``, the action maps model <-> env units, and ``stop_reason(State)``: why the
    env's safety layer stopped the robot (None: it did not), recorded in the episode summary."""

    env: object
    obs_fn: Callable
    operator: Callable
    to_env: Callable
    to_model: Callable
    stop_reason: Callable[[object], str | None] = lambda state: None
    # Whether a done State ended at the time limit (truncation) rather than in success or failure.
    truncated: Callable[[object], bool] = lambda state: bool(
        np.asarray(getattr(state, "metrics", {}).get("truncated", 0.0)) > 0)


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    executed_steps: int = 3  # H_e: control periods of each chunk that run before the next decision
    max_decisions: int = 100  # per episode (the task's max horizon in decision steps)
    keep_observations: bool = False  # store raw observations too (the no_kv_cache mode needs them)
    seed: int = 0


class ActorCore:
    """encode(z_t) + sample(a_prop) with the active policy version; jitted once per shape."""

    def __init__(self, graphs: Graphs, prefix_params, expert_params, subscriber: PolicySubscriber):
        self.graphs, self.subscriber = graphs, subscriber
        self.prefix_params, self.expert_params = prefix_params, expert_params
        self._encode, self._sample, _ = policy.jit_policy(graphs)

    def encode(self, obs):
        return self._encode(self.prefix_params, obs)

    def act(self, obs, rng) -> tuple:
        """-> (ctx, feat, a_prop [B, H, D] model space, policy version)."""
        ctx, feat = self.encode(obs)
        active = self.subscriber.active()
        if active is None:
            raise RuntimeError("no policy version is active yet; the learner publishes one at start")
        version, lora = active  # one consistent pair for this whole inference
        eps = policy.noise(self.graphs, rng, obs.batch_size)
        return ctx, feat, self._sample(self.expert_params, lora, ctx, eps), version


def executed_chunks(executed: np.ndarray, starts: np.ndarray, horizon: int, to_model) -> np.ndarray:
    """Model-space chunks [T, H, D] of an episode's executed commands ``executed`` [N, D] (env
    units): chunk t holds the commands of control steps starts[t] .. starts[t] + H - 1, past the
    episode's end the last one repeated (as ``stream.demos.action_chunks`` pads a
    demonstration), clipped to [-1, 1] (``acob.critic.clip_chunk``)."""
    idx = np.minimum(np.asarray(starts)[:, None] + np.arange(horizon)[None], len(executed) - 1)
    chunks = np.asarray(executed, np.float32)[idx]
    # One [H, D] chunk per call: the same shape as every other call of a jitted to_model.
    return np.stack([np.asarray(clip_chunk(np.asarray(to_model(c))), np.float32) for c in chunks])


def run_actor(run_dir: str, actor_env: ActorEnv, core: ActorCore, codec: ContextCodec, ac: ActorConfig, *,
              critic_dims, critic_steps: int | None, correction_eps: float,
              episodes: int | None = None, stop: threading.Event | None = None,
              before_episode: Callable[[], None] | None = None,
              log: Callable[[str], None] = lambda s: None, on_episode: Callable[[dict], None] | None = None) -> list:
    """Runs episodes until ``episodes`` or ``stop``; commits each (Algorithm 1, actor side).

    ``critic_dims``/``critic_steps`` (P_c) and ``correction_eps`` (eps_a, ACoBConfig) define the
    correction flag c_t stored with each transition. ``before_episode`` runs at every episode
    start (lockstep pacing waits there for the learner)."""
    env, obs_fn, operator = actor_env.env, actor_env.obs_fn, actor_env.operator
    truncated_fn = actor_env.truncated
    to_env, to_model = actor_env.to_env, actor_env.to_model
    exp_log = ExperienceLog(run_dir)
    store = open_writer(f"{run_dir}/contexts", exp_log, say=log)
    stop = stop or threading.Event()
    # Envs that cache their compiled functions (envs.core.Env) share them with every other user.
    step_fn = getattr(env, "jit_step", None) or jax.jit(env.step)
    reset_fn = getattr(env, "jit_reset", None) or jax.jit(env.reset)
    key = jax.random.key(ac.seed)
    np_rng = np.random.default_rng(ac.seed)
    summaries = []
    e = exp_log.next_index()  # a restarted actor continues the episode numbering
    try:
        while not stop.is_set() and (episodes is None or len(summaries) < episodes):
            if before_episode is not None:
                before_episode()
                if stop.is_set():
                    break
            t0 = time.perf_counter()
            state = reset_fn(jax.random.fold_in(key, e))
            if hasattr(operator, "reset"):  # a stateful operator (take-over, hold) starts each episode fresh
                operator.reset()
            ks, vs, masks, feats, states, steps = [], [], [], [], [], {k: [] for k in (
                "a_prop", "intervened", "rewards", "done", "truncated", "n_exec", "takeover")}
            raw, versions, intervention_steps, low_level = [], set(), 0, 0
            executed: list[np.ndarray] = []  # every control step's command (env units), whoever issued it
            # Every control step's BC label: the operator's intended command where it was in control
            # and says what it meant (``last_label``), else the command executed. A demonstration's
            # labels are the same thing: the expert's clean command at each step it executed.
            labelled: list[np.ndarray] = []
            any_label = False

            def keep(obs, ctx, feat):
                """One observation's context, critic inputs and (no_kv_cache) raw observation."""
                ks.append(np.asarray(ctx.k))
                vs.append(np.asarray(ctx.v))
                masks.append(np.asarray(ctx.mask))
                feats.append(np.asarray(feat)[0])
                states.append(np.asarray(obs.state)[0])
                if ac.keep_observations:
                    raw.append(jax.tree.map(lambda x: np.asarray(x)[0], obs))

            for t in range(ac.max_decisions):
                obs = obs_fn(state)
                ctx, feat, a_prop, version = core.act(obs, jax.random.fold_in(key, e * 100_003 + t))
                versions.add(version)
                keep(obs, ctx, feat)
                if not np.all(np.isfinite(np.asarray(a_prop))):  # nothing moves on a broken policy
                    raise FloatingPointError(f"actor: policy version {version} proposed a non-finite chunk at "
                                             f"episode {e}, decision {t}; nothing of it was executed")
                prop_env = np.asarray(to_env(np.asarray(a_prop)[0]))
                intervened, cmd = operator(state, prop_env, np_rng)
                cmd = np.asarray(cmd, np.float32)
                reason = getattr(operator, "last_takeover", None)
                label = getattr(operator, "last_label", None)
                label = None if label is None else np.asarray(label, np.float32)
                any_label |= label is not None
                steps["takeover"].append(float(TAKEOVER_REASONS.index(reason) + 1 if reason else 0))
                if not np.all(np.isfinite(cmd)):
                    raise FloatingPointError(f"actor: the operator returned a non-finite command at episode {e}, "
                                             f"decision {t}; nothing of it was executed")
                rewards = np.zeros(ac.executed_steps, np.float32)
                for h in range(ac.executed_steps):
                    state = step_fn(state, jnp.asarray(cmd[h]))
                    executed.append(cmd[h])
                    labelled.append(cmd[h] if label is None else label[h])
                    rewards[h] = float(state.reward)
                    if bool(state.done):
                        break
                low_level += h + 1
                steps["n_exec"].append(float(h + 1))
                intervention_steps += (h + 1) if intervened else 0
                steps["a_prop"].append(np.asarray(a_prop)[0])
                steps["intervened"].append(float(intervened))
                steps["rewards"].append(rewards)
                done = bool(state.done)
                # A time limit ends the episode but not the task: TD bootstraps through it.
                truncated = done and truncated_fn(state)
                steps["done"].append(float(done and not truncated))
                steps["truncated"].append(float(truncated))
                if done:
                    break
            # Every stored chunk is built as a demonstration's is: the per-step commands (a_exec)
            # or labels (a_bc) at the H control steps from its decision on (padded with the last),
            # not an operator's open-loop intent for steps that later decisions replaced; clipped
            # to the range the policy can output.
            starts = np.concatenate([[0], np.cumsum(steps["n_exec"])[:-1]]).astype(int)
            horizon = len(steps["a_prop"][0])  # the model's chunk H
            steps["a_exec"] = list(executed_chunks(np.stack(executed), starts, horizon, to_model))
            if any_label:
                steps["a_bc"] = list(executed_chunks(np.stack(labelled), starts, horizon, to_model))
            obs = obs_fn(state)  # the final successor context z_{T}
            keep(obs, *core.encode(obs))
            success = bool(state.success)
            extra = jax.tree.map(lambda *x: np.stack(x), *raw) if raw else None  # one Observation [T+1, ...]
            index = commit_episode(
                exp_log, store, codec,
                contexts=(np.concatenate(ks, axis=1), np.concatenate(vs, axis=1), np.concatenate(masks, axis=0)),
                steps=EpisodeSteps(**{k: np.stack(v) for k, v in steps.items()}),
                observations={"feat": np.stack(feats), "state": np.stack(states)}, success=success,
                critic_dims=critic_dims, critic_steps=critic_steps, eps=correction_eps, extra_obs=extra)
            summary = {"episode": index, "success": success, "decisions": len(steps["a_exec"]),
                       "low_level_steps": low_level, "intervention_steps": intervention_steps,
                       "intervened": any(steps["intervened"]), "policy_versions": sorted(versions),
                       "stop_reason": actor_env.stop_reason(state),
                       "seconds": time.perf_counter() - t0}
            summaries.append(summary)
            if on_episode is not None:
                on_episode(summary)
            log(f"actor: episode {index} success={success} decisions={summary['decisions']} "
                f"interventions={intervention_steps} policy v{max(versions)}")
            e = index + 1
    finally:
        store.close()  # releases the writer lock, also when an episode raised
    return summaries
