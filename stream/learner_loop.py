"""The learner process: ingest committed episodes, run Algorithm 1, publish theta, checkpoint.

State on disk (the run directory): ``contexts/`` (K), ``episodes/`` (R and C),
``policy/`` (published LoRA versions), ``checkpoints/`` (orbax learner state).
A restarted learner rebuilds R and C from the episodes, restores the newest
checkpoint, and continues; nothing committed is lost.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import statistics
import threading
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from acob import progress
from acob.checkpoint import restore
from acob.config import ACoBConfig
from acob.learner import make_learner
from acob.lora import to_pure
from acob.state import ACoBState, Graphs
from acob.types import Transition
from stream.access import (
    AccessStats,
    Prefetcher,
    Sampler,
    default_budget_bytes,
    learner_can_start,
    observation_batch,
    retrieve,
    window_transitions,
)
from stream.buffers import ExperienceLog, ReplayBuffer
from stream.codec import ContextCodec
from stream.context_store import ContextStore
from stream.layout import RunLayout
from stream.modes import RamContextCache, get_mode
from stream.policy import FileTransport, PolicyPublisher

__all__ = [
    "StreamConfig",
    "to_device_batch",
    "BatchSource",
    "run_learner",
    "paced_updates",
    "lagged_need",
    "robot_steps_of",
    "LockstepGate",
]


REWARDS = ("env", "progress")


@dataclasses.dataclass(frozen=True)
class StreamConfig:
    """Actor-learner settings (Algorithm 1's B, N_w, N_pub) and the system mode."""

    mode: str = "acob_stream"
    batch: int = 32
    warmup_steps: int = 50  # N_w
    n_pub: int = 10  # N_pub
    checkpoint_every: int = 100
    budget_bytes: int | None = None  # sliding-window byte budget; None: half the available memory
    ram_window_records: int = 4096  # M4's RAM-resident window
    prefetch_depth: int = 2
    workers: int = 2
    poll_s: float = 0.5  # how often new episodes are ingested
    # Pace the learner by robot time: at most this many CTA cycles per second of committed
    # experience (None: as fast as it goes). In simulation the actor is not tied to the wall
    # clock, so pacing is what makes updates per robot minute, and results, comparable.
    updates_per_robot_s: float | None = None
    control_hz: float = 15.0
    # Two-sided pacing: the actor also waits, at each episode start, until the learner has made
    # every update the committed robot time allows. Robot time and updates then advance in
    # lockstep, and a run's outcome does not depend on how fast or loaded the machine is.
    lockstep: bool = False
    # Pipelined lockstep: with L > 0, at each episode start (any robot's) the actor pins exactly
    # the learner's version for the robot time of all committed episodes but the last L, and every
    # robot acts with it until the next episode start; the learner meanwhile makes the updates of
    # the other L. The versions used depend only on the order of the episodes, not on machine
    # speed, and the two roles overlap instead of taking turns (with many robots an episode ends
    # about every wave of decisions, so at L = 0 the actor waits at nearly every one). One host
    # (file transport); the learner keeps L + 2 versions on disk.
    lockstep_lag: int = 0
    # The first this many committed episodes (preloaded demonstrations) are not robot time.
    unpaced_episodes: int = 0
    # An offline stage (ConRFT's): this many CTA cycles on those preloaded episodes alone, with
    # the run's offline learner config, before the actor gets its first policy. Pacing counts
    # only the online updates after it.
    offline_cycles: int = 0
    # The TD target's reward: "env" (the stored, sparse task reward) or "progress" (the change in
    # a progress model's prediction, acob.progress, read from the run's progress_model.npz).
    reward: str = "env"
    seed: int = 0

    def __post_init__(self):
        get_mode(self.mode)
        if self.updates_per_robot_s is not None and not self.updates_per_robot_s > 0:
            raise ValueError(f"updates_per_robot_s must be > 0 or None, got {self.updates_per_robot_s}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.lockstep and self.updates_per_robot_s is None:
            raise ValueError("lockstep pacing needs updates_per_robot_s")
        if self.lockstep_lag < 0 or (self.lockstep_lag and not self.lockstep):
            raise ValueError(f"lockstep_lag must be >= 0 and needs lockstep, got {self.lockstep_lag}")
        if self.offline_cycles < 0 or (self.offline_cycles and not self.unpaced_episodes):
            raise ValueError(
                f"offline_cycles must be >= 0 and needs preloaded episodes (unpaced_episodes > 0), "
                f"got {self.offline_cycles} and {self.unpaced_episodes}"
            )
        if self.batch < 2 or self.batch % 2:
            raise ValueError(f"batch must be even and >= 2 (B/2 from R and from C), got {self.batch}")


def learned_reward(run_dir: str, sc: StreamConfig):
    """The TD target's reward function for ``sc.reward`` (None: the stored rewards)."""
    if sc.reward == "env":
        return None
    path = RunLayout(run_dir).progress_model
    if not os.path.exists(path):
        raise FileNotFoundError(f"StreamConfig.reward = 'progress' needs {path} (experiments.pipeline fits it)")
    return progress.reward_fn(progress.load(path))


def robot_steps_of(index: int, ep: dict, sc: StreamConfig) -> float:
    """Control periods of robot time in committed episode ``index`` (0 for a preloaded demo)."""
    if index < sc.unpaced_episodes:
        return 0.0
    return float(np.sum(ep["n_exec"])) if "n_exec" in ep else float(len(ep["ctx_id"]))


def paced_updates(sc: StreamConfig, robot_steps: float) -> int:
    """CTA cycles the committed robot time allows: the learner stops there until more arrives."""
    return math.ceil(sc.updates_per_robot_s * robot_steps / sc.control_hz - 1e-9)


def lagged_need(sc: StreamConfig, robot_steps: list[float]) -> int:
    """The update step whose version an episode starting now acts with, under lockstep pacing,
    given the robot steps of every committed episode in commit order: the offline stage plus the
    paced updates of all of them, or with ``lockstep_lag`` = L of all but the last L."""
    kept = robot_steps[: max(len(robot_steps) - sc.lockstep_lag, 0)]
    return sc.offline_cycles + paced_updates(sc, float(sum(kept)))


class LockstepGate:
    """Actor side of lockstep pacing: ``wait()`` at an episode start returns once the active
    policy is the learner's version for all robot time committed so far. While the committed
    episodes cannot start the learner yet (Algorithm 1's |R| >= B and |C| >= B) it returns at
    once: the learner first needs the actor's data. Once they can, it also waits through the
    learner's warm-up (its ready marker), so that how long the warm-up takes to compile and run on
    this machine never decides how much robot time the Stage-I policy gets.
    ``subscriber.active()`` gives the actor's (version, params)."""

    def __init__(
        self, run_dir: str, sc: StreamConfig, subscriber, stop: threading.Event, log=lambda s: None, ready=None
    ):
        """``ready()``: whether the learner finished its warm-up and holds every episode committed
        here (default: its marker in the shared run directory; an actor on another host asks the
        learner's policy stream and its uploader)."""
        self.run_dir, self.sc, self.subscriber, self.stop, self.log = run_dir, sc, subscriber, stop, log
        self.ready = ready or (lambda: os.path.exists(RunLayout(run_dir).learner_ready))
        self._log = ExperienceLog(run_dir)
        self.episode_steps: list[float] = []  # robot steps of each committed episode, in commit order
        self.transitions = self.corrections = 0  # committed, as the learner's buffers will hold them
        if sc.lockstep_lag and not hasattr(subscriber.transport, "versions"):
            raise ValueError(
                f"lockstep_lag = {sc.lockstep_lag} needs the learner's versions by step (the file "
                f"transport of one host); an actor on another host runs with lockstep_lag = 0"
            )

    @property
    def robot_steps(self) -> float:
        return float(sum(self.episode_steps))

    def wait(self) -> None:
        for i, ep in self._log.new_episodes():
            self.episode_steps.append(robot_steps_of(i, ep, self.sc))
            self.transitions += len(ep["ctx_id"])
            self.corrections += int(np.count_nonzero(ep["c"] > 0)) if "c" in ep else 0
        need = lagged_need(self.sc, self.episode_steps)
        starts = learner_can_start(self.transitions, self.corrections, self.sc.batch)
        t0, said = time.perf_counter(), False
        while not self.stop.is_set():
            if self.ready():
                if self.sc.lockstep_lag:  # exactly that version, though the learner may be past it
                    if self.subscriber.pin_step(need):
                        return
                else:
                    active = self.subscriber.active()
                    if active is not None and active[0].step >= need:
                        return
            elif not starts:
                return
            if not said and time.perf_counter() - t0 > 30.0:
                self.log(f"actor: waiting for the learner to reach update {need} (lockstep pacing)")
                said = True
            self.stop.wait(0.01)


def to_device_batch(host: Transition, dtype, sharding=None) -> Transition:
    """Host batch -> learner batch: contexts in the learner's dtype, every leaf placed."""

    def cast(c):
        return None if c is None else c.replace(k=np.asarray(c.k, dtype), v=np.asarray(c.v, dtype))

    batch = host.replace(ctx=cast(host.ctx), ctx_next=cast(host.ctx_next))
    return jax.device_put(batch, sharding) if sharding is not None else jax.device_put(batch)


class BatchSource:
    """Samples, retrieves and places batches according to the mode; counts what it costs."""

    def __init__(
        self, sc: StreamConfig, replay: ReplayBuffer, store: ContextStore, codec: ContextCodec, dtype, *, sharding=None
    ):
        self.sc, self.spec = sc, get_mode(sc.mode)
        self.replay, self.codec, self.dtype, self.sharding = replay, codec, dtype, sharding
        self.stats = AccessStats()
        self.reader = RamContextCache(store, sc.ram_window_records) if self.spec.ram_window else store
        if self.spec.ram_window:
            window = sc.ram_window_records
        elif self.spec.sliding_window:
            window = window_transitions(sc.budget_bytes or default_budget_bytes(), store.record_nbytes, sc.batch)
        else:
            window = None
        self.window = window
        self.sampler = Sampler(replay, sc.batch, window, np.random.default_rng(sc.seed))
        self._prefetch: Prefetcher | None = None
        self._need_current = True

    def admit(self, ep: dict) -> None:
        if isinstance(self.reader, RamContextCache):
            self.reader.admit(np.concatenate([ep["ctx_id"], ep["next_ctx_id"]]))

    def host_batch(self) -> Transition:
        idx, from_c = self.sampler.sample(), self.sampler.from_c()
        if self.spec.recompute_prefix:  # M1 reads observations, never contexts
            return observation_batch(self.replay, idx, self.stats, from_c=from_c)
        need_current = self._need_current or not self.spec.objective_aligned
        return retrieve(
            self.replay,
            idx,
            self.reader,
            self.codec,
            need_current=need_current,
            dedup=self.spec.objective_aligned,
            stats=self.stats,
            from_c=from_c,
        )

    def place(self, host: Transition) -> Transition:
        return to_device_batch(host, self.dtype, self.sharding)

    def phase(self, *, need_current: bool) -> None:
        """Critic-only phases (warm-up) fetch successor contexts only; CTA phases both."""
        self.close()
        self._need_current = need_current
        if self.spec.prefetch:
            self._prefetch = Prefetcher(
                self.host_batch, self.place, depth=self.sc.prefetch_depth, workers=self.sc.workers
            )

    def get(self):
        if self._prefetch is not None:
            return self._prefetch.get()
        t0 = time.perf_counter()
        batch = self.place(self.host_batch())
        self.sync_wait_s = getattr(self, "sync_wait_s", 0.0) + time.perf_counter() - t0
        return batch

    @property
    def wait_s(self) -> float:
        """Seconds the learner blocked on batches, over every phase so far."""
        live = self._prefetch.wait_s if self._prefetch is not None else 0.0
        return getattr(self, "_waited", 0.0) + live + getattr(self, "sync_wait_s", 0.0)

    @property
    def bytes_read(self) -> int:
        return int(self.stats.bytes_read)

    def close(self):
        if self._prefetch is not None:
            self._waited = getattr(self, "_waited", 0.0) + self._prefetch.wait_s
            self._prefetch.close()
            self._prefetch = None


def _checkpointer(path: str) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(path), options=ocp.CheckpointManagerOptions(max_to_keep=2, enable_async_checkpointing=True)
    )


def _offline_stage(
    run_dir: str,
    graphs: Graphs,
    acob_offline: ACoBConfig,
    sc: StreamConfig,
    codec: ContextCodec,
    store: ContextStore,
    state: ACoBState,
    mgr,
    rng,
    stop: threading.Event,
    log,
    on_metrics,
    sharding=None,
) -> ACoBState:
    """CTA cycles up to update ``sc.offline_cycles`` on the preloaded episodes alone (resumable
    from the run's checkpoints); the last one is checkpointed."""
    log_r, replay = ExperienceLog(run_dir), ReplayBuffer(acob_offline.gamma)
    for i in log_r.indices()[: sc.unpaced_episodes]:
        replay.add(log_r.read(i))
    if replay.episodes < sc.unpaced_episodes:
        raise RuntimeError(
            f"offline stage: {run_dir} holds {replay.episodes} of its {sc.unpaced_episodes} "
            f"preloaded episodes (preload them before the learner starts)"
        )
    source = BatchSource(sc, replay, store, codec, jnp.dtype(graphs.model.dtype), sharding=sharding)
    if not source.sampler.ready():
        raise RuntimeError(
            f"offline stage: the preloaded episodes give |R| = {replay.size}, |C| = "
            f"{len(replay.corrections)}, fewer than B = {sc.batch} (preload them as corrections)"
        )
    learner = make_learner(graphs, acob_offline, reward=learned_reward(run_dir, sc))
    source.phase(need_current=True)
    step, m = int(state.step), {}
    log(f"learner: offline stage from update {step} to {sc.offline_cycles} on {replay.episodes} preloaded episodes")
    try:
        while step < sc.offline_cycles and not stop.is_set():
            state, m = learner.cta_cycle(state, source.get(), jax.random.fold_in(rng, step))
            step += 1
            if on_metrics is not None:
                on_metrics(step, jax.device_get(m))
            if step % sc.checkpoint_every == 0:
                mgr.save(step, args=ocp.args.StandardSave(state))
    finally:
        source.close()
    if step >= sc.offline_cycles and mgr.latest_step() != step:
        mgr.save(step, args=ocp.args.StandardSave(state), force=True)
    mgr.wait_until_finished()
    if m:
        log(
            f"learner: offline stage at update {step}: td {float(m['td_loss']):.4f}, "
            f"cql {float(m.get('cql_penalty', float('nan'))):.4f}, bc {float(m['bc_loss']):.4f}"
        )
    return state


def run_learner(
    run_dir: str,
    graphs: Graphs,
    acob: ACoBConfig,
    sc: StreamConfig,
    codec: ContextCodec,
    init_state: Callable[[], ACoBState],
    *,
    max_cycles: int | None = None,
    max_seconds: float | None = None,
    stop: threading.Event | None = None,
    sharding=None,
    learner=None,
    log: Callable[[str], None] = lambda s: None,
    on_metrics: Callable[[int, dict], None] | None = None,
    data_wait_s: float | None = None,
    say_every_s: float = 60.0,
    acob_offline: ACoBConfig | None = None,
) -> dict:
    """Runs the learner until ``max_cycles`` CTA cycles, ``max_seconds`` or ``stop``; returns a summary.

    With ``sc.offline_cycles`` it first runs the offline stage (``acob_offline``) on the
    preloaded episodes and publishes no policy before it ends. Before its first online update
    it waits for |R| >= B and |C| >= B, saying how far it is every ``say_every_s``, and raises
    TimeoutError after ``data_wait_s`` (None: as long as it takes)."""
    if sc.offline_cycles and acob_offline is None:
        raise ValueError(
            f"StreamConfig.offline_cycles = {sc.offline_cycles} needs acob_offline (the offline stage's learner config)"
        )
    offline = sc.offline_cycles
    paths = RunLayout(run_dir)
    stop = stop or threading.Event()
    store = ContextStore.open(paths.contexts, writable=False)
    log_r = ExperienceLog(run_dir)
    replay = ReplayBuffer(acob.gamma)
    source = BatchSource(sc, replay, store, codec, jnp.dtype(graphs.model.dtype), sharding=sharding)

    robot_steps = [0.0]  # control periods of committed experience
    # Pipelined lockstep: the update step after each committed episode, where the learner publishes
    # (and keeps) its version for actors that start an episode sc.lockstep_lag episodes later.
    pins: collections.deque[int] = collections.deque()
    # Under pipelined lockstep the learner reads episodes ahead of its updates; each waits here and
    # joins the buffers once the updates of the episodes before it are made (at the step where an
    # unlagged learner would have received it), so which data each update samples from does not
    # depend on how far ahead the actor ran. Until the online updates begin, every episode joins.
    held: collections.deque[tuple[int, dict]] = collections.deque()
    online = [False]

    def ingest():
        n = 0
        for i, ep in log_r.new_episodes():
            if sc.lockstep_lag:  # (a lag needs pacing: TrainConfig refuses one without it)
                held.append((offline + paced_updates(sc, robot_steps[0]), ep))  # updates owed before it
                robot_steps[0] += robot_steps_of(i, ep, sc)
                pins.append(offline + paced_updates(sc, robot_steps[0]))
            else:
                robot_steps[0] += robot_steps_of(i, ep, sc)
                replay.add(ep)
                source.admit(ep)
            n += 1
        if not online[0]:
            admit(None)
        return n

    def admit(step):
        """Held episodes into the buffers: all (step None), or those due by update ``step``."""
        while held and (step is None or held[0][0] <= step):
            ep = held.popleft()[1]
            replay.add(ep)
            source.admit(ep)

    def paced(step):
        """True while the learner is ahead of the robot-time budget (then it waits for experience)."""
        if sc.updates_per_robot_s is None:
            return False
        return step - offline >= paced_updates(sc, robot_steps[0])

    mgr = _checkpointer(paths.checkpoints)
    latest = mgr.latest_step()
    # A learner resumed past its first online update admits, under pipelined lockstep, only the
    # episodes due by its checkpoint; the rest join as its updates reach them.
    online[0] = latest is not None and latest > offline
    ingest()
    admit(latest if online[0] else None)
    log(f"learner: rebuilt R ({replay.size} transitions, {replay.episodes} episodes) and C ({len(replay.corrections)})")
    state = init_state()
    if latest is not None:
        state = restore(mgr, latest, state, paths.checkpoints)
        log(f"learner: resumed from checkpoint at update {latest}")
    rng = jax.random.key(sc.seed)
    if int(state.step) < offline:
        state = _offline_stage(
            run_dir, graphs, acob_offline, sc, codec, store, state, mgr, rng, stop, log, on_metrics, sharding
        )
        if int(state.step) < offline:  # stopped during the offline stage: nothing is published
            mgr.close()
            return {"cta_cycles": 0, "ready": False, "step": int(state.step)}
    learner = learner or make_learner(graphs, acob, reward=learned_reward(run_dir, sc))
    # A lagged actor may still ask for the version of any of the last lockstep_lag + 1 episodes.
    transport = FileTransport(paths.policy, keep=max(3, sc.lockstep_lag + 2))
    publisher = PolicyPublisher(transport, dtype=graphs.model.dtype)
    publisher.publish(int(state.step), to_pure(state.lora), block=True)
    t_start = time.perf_counter()

    def publish_now(step):
        """This step's version, landed before the next update (a waiting actor asks for it)."""
        publisher.close()  # an asynchronous publication still in flight lands first
        if publisher.last_published is None or publisher.last_published.step != step:
            publisher.publish(step, to_pure(state.lora), block=True)

    def out_of_time():
        return stop.is_set() or (max_seconds is not None and time.perf_counter() - t_start > max_seconds)

    waited0 = said = time.monotonic()
    while not source.sampler.ready():  # Algorithm 1: wait until |R| >= B and |C| >= B
        if out_of_time():
            return {"cta_cycles": 0, "ready": False}
        now = time.monotonic()
        have = f"|R| = {replay.size}, |C| = {len(replay.corrections)}, B = {sc.batch}"
        if data_wait_s is not None and now - waited0 > data_wait_s:
            publisher.close()
            raise TimeoutError(
                f"learner: not enough experience in {run_dir} after {data_wait_s:g} s ({have}); "
                f"is the actor running? (python -m stream.launch --role=actor)"
            )
        if now - said >= say_every_s:
            log(f"learner: waiting for experience ({have}; {now - waited0:.0f} s)")
            said = now
        time.sleep(0.05)
        ingest()
        admit(None)  # nothing to update from yet: every episode read joins
    if latest is None and not offline:  # the offline stage trained the critic already
        source.phase(need_current=acob.cql_alpha > 0)  # Cal-QL samples policy actions at z_t
        for w in range(sc.warmup_steps):
            state, m = learner.critic_warmup(state, source.get(), jax.random.fold_in(rng, 10**8 + w))
        log(f"learner: critic warm-up done ({sc.warmup_steps} steps), td {float(m['td_loss']):.4f}")
    source.phase(need_current=True)
    with open(RunLayout(run_dir).learner_ready, "w"):
        pass
    latencies, last_poll, first_cycle_s = [], time.perf_counter(), float("nan")
    cycle_end: list[float] = []  # learner time at the end of each cycle (throughput over time)
    wait0, bytes0, cycles = source.wait_s, source.bytes_read, 0
    t0 = time.perf_counter()
    # max_seconds bounds the timed cycles: warm-up and the first (compiling) cycle do not count.
    while not (stop.is_set() or (cycles > 0 and out_of_time())) and (max_cycles is None or cycles < max_cycles):
        step = int(state.step)
        online[0] = True
        admit(step)
        while pins and pins[0] < step:
            pins.popleft()
        if pins and pins[0] == step:  # an episode boundary: a lagged actor asks for exactly this version
            publish_now(step)
        if paced(step):
            if sc.lockstep:  # caught up: publish this version, which the waiting actor asks for
                publish_now(step)
            time.sleep(0.05)
            ingest()
            continue
        c0 = time.perf_counter()
        state, m = learner.cta_cycle(state, source.get(), jax.random.fold_in(rng, step))
        m = jax.device_get(m)  # one sync per cycle: latencies are real, not dispatch times
        if cycles == 0:  # the first cycle compiles: keep it out of the throughput figures
            first_cycle_s = time.perf_counter() - c0
            t0 = t_start = time.perf_counter()  # max_seconds counts from here: compiles are not throughput
            wait0, bytes0 = source.wait_s, source.bytes_read
        else:
            latencies.append(time.perf_counter() - c0)
        cycle_end.append(time.perf_counter() - t0)
        m["cycle_s"] = time.perf_counter() - c0  # this cycle's wall time, batch retrieval included
        cycles += 1
        step += 1
        if on_metrics is not None:
            on_metrics(step, m)
        if step % sc.n_pub == 0 and not sc.lockstep_lag:  # lagged actors take boundary versions only
            publisher.publish(step, to_pure(state.lora))
        if step % sc.checkpoint_every == 0:
            mgr.save(step, args=ocp.args.StandardSave(state))
        if time.perf_counter() - last_poll > sc.poll_s:
            ingest()
            last_poll = time.perf_counter()
    elapsed = time.perf_counter() - t0
    source.close()
    publisher.publish(int(state.step), to_pure(state.lora), block=True)
    mgr.wait_until_finished()
    if mgr.latest_step() != int(state.step):
        mgr.save(int(state.step), args=ocp.args.StandardSave(state), force=True)
        mgr.wait_until_finished()
    mgr.close()
    return {
        "mode": sc.mode,
        "cta_cycles": cycles,
        "cta_per_s": max(cycles - 1, 0) / max(elapsed, 1e-9),
        "first_cycle_s": first_cycle_s,
        "latency_mean_s": statistics.fmean(latencies) if latencies else float("nan"),
        "latency_median_s": statistics.median(latencies) if latencies else float("nan"),
        "learner_wait_fraction": (source.wait_s - wait0) / max(elapsed, 1e-9),
        "bytes_read": source.bytes_read - bytes0,
        "batch_assembly_s": source.stats.assemble_s,
        "replay_size": replay.size,
        "corrections": int(len(replay.corrections)),
        "step": int(state.step),
        "ready": True,
        "state": state,
        "cycle_end_s": cycle_end,
    }
