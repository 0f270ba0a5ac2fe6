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

import contextlib
import copy
import dataclasses
import functools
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
from stream.policy import PolicySubscriber, PolicyVersion

__all__ = ["PHASES", "ActorConfig", "ActorCore", "ActorEnv", "Operator", "executed_chunks", "run_actor"]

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
        np.asarray(getattr(state, "metrics", {}).get("truncated", 0.0)) > 0
    )

    def for_robot(self) -> ActorEnv:
        """Another robot's ActorEnv: the same env and compiled functions, its own operator state.

        A stateful operator (one with ``spawn``) gives a copy that starts fresh; a stateless one
        is shared. Robots built this way compile each function once, not once per robot (on a
        GPU at 64 robots, per-robot copies compiled for minutes before the first episode)."""
        spawn = getattr(self.operator, "spawn", None)
        if spawn is not None:
            return dataclasses.replace(self, operator=spawn())
        if hasattr(self.operator, "reset"):  # stateful without spawn: a copy of its own
            return dataclasses.replace(self, operator=copy.deepcopy(self.operator))
        return self


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    executed_steps: int = 3  # H_e: control periods of each chunk that run before the next decision
    max_decisions: int = 100  # per episode (the task's max horizon in decision steps)
    keep_observations: bool = False  # store raw observations too (the no_kv_cache mode needs them)
    seed: int = 0
    # Simulated robots one actor runs side by side: one batched inference per decision for all of
    # them, each robot's episode committed the moment it ends (robot time adds up over robots).
    num_robots: int = 1
    # How the robots' control periods run: "host", each robot's compiled step in turn; "vmap", all
    # robots' H_e steps as one batched program (robots that finished hold still); "auto": vmap on
    # an accelerator, host on CPU (where XLA runs a vmapped MJX step about 5x slower per robot:
    # measured on this project's CPU machine, docs/benchmarks.md).
    robots_step: str = "auto"

    def __post_init__(self):
        if self.num_robots < 1:
            raise ValueError(f"num_robots must be >= 1, got {self.num_robots}")
        if self.robots_step not in ("auto", "host", "vmap"):
            raise ValueError(f"robots_step must be 'auto', 'host' or 'vmap', got {self.robots_step!r}")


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


class _Episode:
    """One robot's episode in flight: its env state and everything commit_episode will need.
    Held for this one episode only, so the actor's memory is bounded at any number of robots."""

    def __init__(self, robot: int, number: int, state, keep_observations: bool):
        self.robot, self.number, self.state, self.t, self.done = robot, number, state, 0, False
        self.keep_observations, self.t0 = keep_observations, time.perf_counter()
        self.ks, self.vs, self.masks, self.feats, self.states, self.raw = [], [], [], [], [], []
        self.steps = {
            k: []
            for k in (
                "a_prop",
                "intervened",
                "rewards",
                "done",
                "truncated",
                "n_exec",
                "takeover",
                "policy_epoch",
                "policy_step",
            )
        }
        self.intervention_steps, self.low_level = 0, 0
        self.executed: list[np.ndarray] = []  # every control step's command (env units), whoever issued it
        # Every control step's BC label: the operator's intended command where it was in control
        # and says what it meant (``last_label``), else the command executed. A demonstration's
        # labels are the same thing: the expert's clean command at each step it executed.
        self.labelled: list[np.ndarray] = []
        self.any_label = False

    def keep(self, obs, ctx, feat, j: int) -> None:
        """Row ``j`` of a batched observation's context, critic inputs and raw observation."""
        self.ks.append(np.asarray(ctx.k)[:, j : j + 1])
        self.vs.append(np.asarray(ctx.v)[:, j : j + 1])
        self.masks.append(np.asarray(ctx.mask)[j : j + 1])
        self.feats.append(np.asarray(feat)[j])
        self.states.append(np.asarray(obs.state)[j])
        if self.keep_observations:
            self.raw.append(jax.tree.map(lambda x: np.asarray(x)[j], obs))


def _stack_obs(obs_list):
    """Observations of batch one -> one batch (a robot's row j is obs_list[j]); one stays as it is."""
    if len(obs_list) == 1:
        return obs_list[0]
    return jax.tree.map(lambda *x: np.concatenate([np.asarray(v) for v in x], axis=0), *obs_list)


_JITTED: dict[int, tuple] = {}  # id(env) -> (env, step, reset): the few envs without their own


def _env_fns(env):
    # Envs that cache their compiled functions (envs.ArmEnv) share them with every other user;
    # another env is jitted once per env object (the process's ActorEnv: one pair of programs for
    # every actor of the process). The entry holds the env, so its id is not reused meanwhile.
    step, reset = getattr(env, "jit_step", None), getattr(env, "jit_reset", None)
    if step is not None and reset is not None:
        return step, reset
    entry = _JITTED.get(id(env))
    if entry is None:
        while len(_JITTED) >= 8:
            _JITTED.pop(next(iter(_JITTED)), None)
        entry = _JITTED[id(env)] = (env, step or jax.jit(env.step), reset or jax.jit(env.reset))
    return entry[1:]


def run_actor(
    run_dir: str,
    actor_env: ActorEnv | list[ActorEnv],
    core: ActorCore,
    codec: ContextCodec,
    ac: ActorConfig,
    *,
    critic_dims,
    critic_steps: int | None,
    correction_eps: float,
    episodes: int | None = None,
    stop: threading.Event | None = None,
    before_episode: Callable[[], None] | None = None,
    log: Callable[[str], None] = lambda s: None,
    on_episode: Callable[[dict], None] | None = None,
    phase_s: dict[str, float] | None = None,
) -> list:
    """Runs episodes until ``episodes`` or ``stop``; commits each (Algorithm 1, actor side).

    ``actor_env``: one ActorEnv per robot (``ac.num_robots`` of them; one may be passed bare for
    a single robot). Each decision encodes every robot's prefix and samples every robot's chunk
    in one ``core.act`` call (one policy version for all of them); each robot's operator then
    judges its own proposal and its robot runs the chunk. A robot whose episode ends is
    committed at once and starts its next episode while the others go on.

    ``critic_dims``/``critic_steps`` (P_c) and ``correction_eps`` (eps_a, ACoBConfig) define the
    correction flag c_t stored with each transition. ``before_episode`` runs at every episode
    start (lockstep pacing waits there for the learner). ``phase_s``, if given, gathers the wall
    seconds spent in each of ``PHASES`` (host clock: device work still running when a phase ends is
    counted in the phase that waits for it), for benchmarks to say where an actor's time goes."""
    clock = _PhaseClock(phase_s)
    envs_ = list(actor_env) if isinstance(actor_env, (list, tuple)) else [actor_env]
    n = len(envs_)
    if n != ac.num_robots:
        raise ValueError(f"run_actor: {n} ActorEnvs for num_robots={ac.num_robots}; give one per robot")
    fns = [_env_fns(ae.env) for ae in envs_]
    exp_log = ExperienceLog(run_dir)
    store = open_writer(f"{run_dir}/contexts", exp_log, say=log)
    stop = stop or threading.Event()
    key = jax.random.key(ac.seed)
    np_rng = np.random.default_rng(ac.seed)
    summaries: list[dict] = []
    number = exp_log.next_index()  # a restarted actor continues the episode numbering
    robots: list[_Episode | None] = [None] * n
    mode = ac.robots_step
    if mode == "auto":
        mode = "host" if jax.default_backend() == "cpu" else "vmap"
    vmapped = mode == "vmap" and n > 1
    batched = _batched_chunk(envs_[0].env.step, ac.executed_steps) if vmapped else None

    def start(i: int) -> None:
        nonlocal number
        if before_episode is not None:
            with clock("gate"):
                before_episode()
        if stop.is_set():
            return
        ae = envs_[i]
        with clock("reset"):
            state = fns[i][1](jax.random.fold_in(key, number))
            # batched robots' States live on the host (_run_batched), from the first decision on
            state = jax.device_get(state) if vmapped else jax.block_until_ready(state)
        if hasattr(ae.operator, "reset"):  # a stateful operator (take-over, hold) starts each episode fresh
            ae.operator.reset()
        robots[i] = _Episode(i, number, state, ac.keep_observations)
        number += 1

    def finish(ep: _Episode) -> None:
        ae = envs_[ep.robot]
        steps = ep.steps
        # Every stored chunk is built as a demonstration's is: the per-step commands (a_exec)
        # or labels (a_bc) at the H control steps from its decision on (padded with the last),
        # not an operator's open-loop intent for steps that later decisions replaced; clipped
        # to the range the policy can output.
        starts = np.concatenate([[0], np.cumsum(steps["n_exec"])[:-1]]).astype(int)
        horizon = len(steps["a_prop"][0])  # the model's chunk H
        steps["a_exec"] = list(executed_chunks(np.stack(ep.executed), starts, horizon, ae.to_model))
        if ep.any_label:
            steps["a_bc"] = list(executed_chunks(np.stack(ep.labelled), starts, horizon, ae.to_model))
        obs = ae.obs_fn(ep.state)  # the final successor context z_{T}
        ctx, feat = core.encode(obs)
        ep.keep(obs, ctx, feat, 0)
        success = bool(ep.state.success)
        extra = jax.tree.map(lambda *x: np.stack(x), *ep.raw) if ep.raw else None  # one Observation [T+1, ...]
        index = commit_episode(
            exp_log,
            store,
            codec,
            contexts=(np.concatenate(ep.ks, axis=1), np.concatenate(ep.vs, axis=1), np.concatenate(ep.masks, axis=0)),
            steps=EpisodeSteps(**{k: np.stack(v) for k, v in steps.items()}),
            observations={"feat": np.stack(ep.feats), "state": np.stack(ep.states)},
            success=success,
            critic_dims=critic_dims,
            critic_steps=critic_steps,
            eps=correction_eps,
            extra_obs=extra,
            robot=ep.robot,
        )
        versions = sorted({PolicyVersion(int(e), int(s)) for e, s in zip(steps["policy_epoch"], steps["policy_step"])})
        summary = {
            "episode": index,
            "robot": ep.robot,
            "success": success,
            "decisions": len(steps["a_exec"]),
            "low_level_steps": ep.low_level,
            "intervention_steps": ep.intervention_steps,
            "intervened": any(steps["intervened"]),
            "policy_versions": versions,
            "stop_reason": ae.stop_reason(ep.state),
            "seconds": time.perf_counter() - ep.t0,
        }
        summaries.append(summary)
        if on_episode is not None:
            on_episode(summary)
        log(
            f"actor: episode {index} (robot {ep.robot}) success={success} decisions={summary['decisions']} "
            f"interventions={ep.intervention_steps} policy v{versions[-1]}"
        )

    def wanted() -> bool:  # another episode may start: the count asked for is not yet in flight
        in_flight = sum(r is not None for r in robots)
        return not stop.is_set() and (episodes is None or len(summaries) + in_flight < episodes)

    try:
        while True:
            for i in range(n):
                if robots[i] is None and wanted():
                    start(i)
            live = [r for r in robots if r is not None]
            if not live:
                break
            with clock("observe"):
                obs_rows = [envs_[r.robot].obs_fn(r.state) for r in live]
                # Always n rows (idle robots' rows repeat a live one): one compiled shape per run.
                obs = _stack_obs(obs_rows + [obs_rows[0]] * (n - len(live)))
            first = live[0]  # with one robot: the key of (episode, decision), as always
            with clock("policy"):
                ctx, feat, a_prop, version = core.act(obs, jax.random.fold_in(key, first.number * 100_003 + first.t))
                a_prop = np.asarray(a_prop)
            if not np.all(np.isfinite(a_prop[: len(live)])):  # nothing moves on a broken policy
                raise FloatingPointError(
                    f"actor: policy version {version} proposed a non-finite chunk at "
                    f"episode {first.number}, decision {first.t}; nothing of it was executed"
                )
            with clock("operator"):
                cmds = [
                    _decide(ep, envs_[ep.robot], obs, ctx, feat, a_prop[j], version, j, np_rng)
                    for j, ep in enumerate(live)
                ]
            with clock("physics"):
                if vmapped:
                    _run_batched(live, cmds, envs_, batched, n, ac)
                else:
                    for ep, (cmd, label, intervened) in zip(live, cmds):
                        _run_chunk(ep, envs_[ep.robot], fns[ep.robot][0], cmd, label, intervened, ac)
            for ep in live:
                if ep.done or ep.t >= ac.max_decisions:
                    with clock("commit"):
                        finish(ep)
                    robots[ep.robot] = None
    finally:
        store.close()  # releases the writer lock, also when an episode raised
    return summaries


# Where an actor's wall time goes, in the order of a decision (run_actor's ``phase_s``): waiting at
# an episode start (lockstep), resets, model observations, the batched policy call, the operators
# (and the decision's bookkeeping), the control periods, committing finished episodes.
PHASES = ("gate", "reset", "observe", "policy", "operator", "physics", "commit")


class _PhaseClock:
    """``with clock(phase):`` adds the block's wall seconds to ``out[phase]`` (nothing if out is None)."""

    def __init__(self, out: dict[str, float] | None):
        self.out = out
        if out is not None:
            for p in PHASES:
                out.setdefault(p, 0.0)

    @contextlib.contextmanager
    def __call__(self, phase: str):
        if self.out is None:
            yield
            return
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.out[phase] += time.perf_counter() - t0


def _decide(ep: _Episode, ae: ActorEnv, obs, ctx, feat, a_prop, version, j: int, np_rng):
    """Robot ``ep.robot``'s decision from row ``j`` of the batched inference: the operator judges
    the proposal. -> (command chunk [H, D] env units, BC label or None, intervened)."""
    operator = ae.operator
    ep.keep(obs, ctx, feat, j)
    prop_env = np.asarray(ae.to_env(a_prop))
    intervened, cmd = operator(ep.state, prop_env, np_rng)
    cmd = np.asarray(cmd, np.float32)
    reason = getattr(operator, "last_takeover", None)
    label = getattr(operator, "last_label", None)
    label = None if label is None else np.asarray(label, np.float32)
    ep.any_label |= label is not None
    ep.steps["takeover"].append(float(TAKEOVER_REASONS.index(reason) + 1 if reason else 0))
    if not np.all(np.isfinite(cmd)):
        raise FloatingPointError(
            f"actor: the operator returned a non-finite command at episode {ep.number}, "
            f"decision {ep.t}; nothing of it was executed"
        )
    ep.steps["a_prop"].append(a_prop)
    ep.steps["intervened"].append(float(intervened))
    epoch, step = version  # recorded per decision: a swap may land mid-episode
    ep.steps["policy_epoch"].append(np.int32(epoch))
    ep.steps["policy_step"].append(np.int32(step))
    return cmd, label, intervened


def _run_chunk(ep: _Episode, ae: ActorEnv, step_fn, cmd, label, intervened, ac: ActorConfig) -> None:
    """The robot runs the chunk's first H_e commands (fewer if the episode ends), one compiled
    control period at a time."""
    rewards = np.zeros(ac.executed_steps, np.float32)
    state = ep.state
    for h in range(ac.executed_steps):
        state = step_fn(state, jnp.asarray(cmd[h]))
        rewards[h] = float(state.reward)
        if bool(state.done):
            break
    _ran(ep, ae, state, cmd, label, intervened, rewards, h + 1)


def _ran(ep: _Episode, ae: ActorEnv, state, cmd, label, intervened, rewards, n_exec: int) -> None:
    """Records a decision's ``n_exec`` executed control periods and the State they left."""
    for h in range(n_exec):
        ep.executed.append(cmd[h])
        ep.labelled.append(cmd[h] if label is None else label[h])
    ep.state = state
    ep.low_level += n_exec
    ep.steps["n_exec"].append(float(n_exec))
    ep.intervention_steps += n_exec if intervened else 0
    ep.steps["rewards"].append(rewards)
    done = bool(state.done)
    # A time limit ends the episode but not the task: TD bootstraps through it.
    truncated = done and ae.truncated(state)
    ep.steps["done"].append(float(done and not truncated))
    ep.steps["truncated"].append(float(truncated))
    ep.done = done
    ep.t += 1


def _rows(mask, a, b):
    """Per robot (leading axis) where(mask, a, b)."""
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


@functools.lru_cache(maxsize=8)  # envs hash by config: robots of one task share the program
def _batched_chunk(step, executed_steps: int):
    """(stacked State [N], commands [N, H_e, D], live [N]) -> (State, rewards [N, H_e], done [N, H_e]):
    every robot's H_e control periods in one program; a robot that is done, or idle, holds still."""

    def run(states, cmds, live):
        def one(s, a):
            s2 = jax.vmap(step)(s, a)
            s = _rows((s.done <= 0) & live, s2, s)
            return s, (s.reward, s.done)

        states, (r, d) = jax.lax.scan(one, states, jnp.swapaxes(cmds, 0, 1)[:executed_steps])
        return states, r.T, d.T

    return jax.jit(run)


def _run_batched(live: list[_Episode], cmds, envs_, batched, n: int, ac: ActorConfig) -> None:
    """All live robots' chunks as one batched call (idle rows repeat a live robot and hold still).
    The robots are copies of one task: the first robot's env steps them all."""
    rows = live + [live[0]] * (n - len(live))
    # Robots' States live on the host between calls: one transfer each way per decision. Slicing
    # and stacking device arrays leaf by leaf costs a dispatch per leaf and robot (an MJX State
    # has about 110 leaves: 50 ms per robot per decision on CPU, and new programs per shape).
    states = jax.tree.map(lambda *x: np.stack(x), *[jax.device_get(ep.state) for ep in rows])
    a = np.stack([cmds[j][0] if j < len(live) else cmds[0][0] for j in range(n)])
    alive = np.arange(n) < len(live)
    out, rewards, done = jax.device_get(batched(states, jnp.asarray(a), jnp.asarray(alive)))
    for j, (ep, (cmd, label, intervened)) in enumerate(zip(live, cmds)):
        ended = np.flatnonzero(done[j] > 0)
        n_exec = int(ended[0]) + 1 if ended.size else ac.executed_steps
        r = np.zeros(ac.executed_steps, np.float32)
        r[:n_exec] = rewards[j, :n_exec]
        _ran(ep, envs_[ep.robot], jax.tree.map(lambda x, j=j: x[j], out), cmd, label, intervened, r, n_exec)
