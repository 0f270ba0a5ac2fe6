"""R and C: episode commit, the on-disk history, and the in-memory replay index.

An episode is committed in two durable steps: its T + 1 contexts go into the
ContextStore (fsynced, deduplicated), then its transitions, holding current and
successor context ids, are written as one ``.npz`` by write-then-rename. After
a crash an episode is therefore either fully present (file and every context)
or absent (at worst some orphaned, harmless contexts). The learner rebuilds R
and C from these files; C is the subset of R with c_t = 1, kept as indices.

Episode files hold only arrays (``np.load(..., allow_pickle=False)``).
"""

from __future__ import annotations

import dataclasses
import os
import re
import threading

import numpy as np

from acob.atomic import atomic_open
from acob.config import ACoBConfig
from acob.critic import correction_flags_of
from acob.types import Observation
from stream.codec import ContextCodec
from stream.context_store import ContextStore
from stream.layout import RunLayout

__all__ = [
    "TAKEOVER_REASONS",
    "PROVENANCE_KEYS",
    "EPISODE_COLUMNS",
    "EpisodeSteps",
    "commit_episode",
    "ExperienceLog",
    "open_writer",
    "chunk_returns",
    "ReplayBuffer",
]


@dataclasses.dataclass(frozen=True)
class EpisodeSteps:
    """An episode's T decisions as the actor hands them to ``commit_episode`` (model space):
    executed and proposed chunks [T, H, D], i_t [T], the executed periods' rewards [T, He],
    done [T] (termination: success, failure or a protective stop; Eq. 6's d_t), and
    ``n_exec`` [T], the control periods each decision ran (robot time and intervention counts
    in low-level steps are then exact, also after a restart; None: H_e).

    ``truncated`` [T]: 1 where the episode ended at its time limit (not a termination: TD
    bootstraps through it; None: never). ``a_bc`` [T, H, D]: the chunk behaviour cloning
    imitates where it differs from the executed one (a DART demonstration executes noisy
    commands and is labelled with the clean ones; None: ``a_exec``). The critic reads a_exec
    and a_prop, BC reads a_bc. ``takeover`` [T]: 0, or 1 + the index in ``TAKEOVER_REASONS`` of
    why the operator took over at that decision (None: not recorded). ``policy_epoch`` and
    ``policy_step`` [T]: the published policy version (PolicyVersion) each decision's proposal
    came from (None: not recorded, as for demonstrations)."""

    a_exec: np.ndarray
    a_prop: np.ndarray
    intervened: np.ndarray
    rewards: np.ndarray
    done: np.ndarray
    n_exec: np.ndarray | None = None
    truncated: np.ndarray | None = None
    a_bc: np.ndarray | None = None
    takeover: np.ndarray | None = None
    policy_epoch: np.ndarray | None = None
    policy_step: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            f.name: np.asarray(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not None
        }


# Per-observation arrays (leading dim T + 1: every step's observation and the final successor).
OBS_KEYS = ("feat", "state")
# Why an operator took over (envs.operator.SimulatedOperator's reasons), stored as 1 + index.
TAKEOVER_REASONS = ("tolerance", "stall")
# Episode-file columns that say where an episode came from (which robot, which policy versions)
# and that no loss reads: the replay buffer leaves them on disk.
PROVENANCE_KEYS = ("robot", "policy_epoch", "policy_step", "source_actor", "source_episode")
_EP = re.compile(r"^ep_(\d{8})\.npz$")
# Episode-file columns of raw observations and of their successors, one per Observation field
# (a flat .npz names its arrays).
_RAW = {f.name: f"obs_{f.name}" for f in dataclasses.fields(Observation)}
_RAW_NEXT = {f.name: f"obs_next_{f.name}" for f in dataclasses.fields(Observation)}
# Every column an episode file can hold (commit_episode's; an uploaded episode also carries
# ``source_actor`` and ``source_episode``: which actor committed it first, under which index).
EPISODE_COLUMNS = frozenset(
    {"ctx_id", "next_ctx_id", "ctx_mask", "next_ctx_mask", "c", "success"}
    | {f"{k}{s}" for k in OBS_KEYS for s in ("", "_next")}
    | {f.name for f in dataclasses.fields(EpisodeSteps)}
    | set(PROVENANCE_KEYS)
    | set(_RAW.values())
    | set(_RAW_NEXT.values())
)


class ExperienceLog:
    """The durable history: ``run_dir/episodes/ep_XXXXXXXX.npz`` in commit order."""

    def __init__(self, run_dir: str):
        self.dir = RunLayout(run_dir).episodes
        os.makedirs(self.dir, exist_ok=True)
        self._seen: set[int] = set()
        self._next: int | None = None  # the writer's next index, listed once then counted

    def indices(self) -> list[int]:
        return sorted(int(m.group(1)) for f in os.listdir(self.dir) if (m := _EP.match(f)))

    def next_index(self) -> int:
        idx = self.indices()
        return idx[-1] + 1 if idx else 0

    def write(self, arrays: dict[str, np.ndarray]) -> int:
        index = self.next_index() if self._next is None else self._next
        final = os.path.join(self.dir, f"ep_{index:08d}.npz")
        with atomic_open(final, "wb", tmp_name=f".tmp_{index:08d}_{os.getpid()}.npz") as f:
            np.savez(f, **arrays)
        self._next = index + 1
        return index

    def max_context_id(self) -> int:
        """The highest context id any committed episode refers to (-1: none)."""
        top = -1
        for i in self.indices():
            with np.load(os.path.join(self.dir, f"ep_{i:08d}.npz"), allow_pickle=False) as z:
                top = max(top, int(z["next_ctx_id"].max()), int(z["ctx_id"].max()))
        return top

    def remove_temporary(self) -> int:
        """Deletes the ``.tmp_*`` files killed writers left (writer only: a live one may be writing)."""
        n = 0
        for f in os.listdir(self.dir):
            if f.startswith(".tmp_"):
                os.remove(os.path.join(self.dir, f))
                n += 1
        return n

    def read(self, index: int, keys=None) -> dict[str, np.ndarray]:
        """Committed episode ``index``: every array, or only those of ``keys`` it holds (the others
        are not read from the file)."""
        with np.load(os.path.join(self.dir, f"ep_{index:08d}.npz"), allow_pickle=False) as z:
            return {k: z[k] for k in z.files if keys is None or k in keys}

    def new_episodes(self):
        """Episodes not yet returned by this reader, in order (recovery and live tailing)."""
        for i in self.indices():
            if i not in self._seen:
                self._seen.add(i)
                yield i, self.read(i)


def open_writer(store_path: str, log: ExperienceLog, say=lambda s: None) -> ContextStore:
    """The run's one context-store writer (an exclusive lock), after a crash made clean: the
    contexts a killed commit stored for an episode that was never written are reclaimed (ids
    past the last one any committed episode refers to), and its temporary files deleted."""
    store = ContextStore.open(store_path)
    try:
        orphans = store.reclaim(log.max_context_id() + 1)
        tmp = log.remove_temporary()
    except BaseException:
        store.close()
        raise
    if orphans or tmp:
        say(f"stream: reclaimed {orphans} orphan contexts and {tmp} temporary files of an interrupted commit")
    return store


def commit_episode(
    log: ExperienceLog,
    store: ContextStore,
    codec: ContextCodec,
    *,
    contexts,
    steps: EpisodeSteps,
    observations: dict,
    success: bool,
    critic_dims,
    eps: float,
    extra_obs: Observation | None = None,
    critic_steps: int | None = None,
    robot: int | None = None,
) -> int:
    """Commits one episode (Algorithm 1: attach y_suc, append to R, C and K). Returns its index.

    contexts: (k, v [L, T+1, Tp, Hkv, Dh], mask [T+1, Tp]) for every observation and the final successor.
    steps: the T decisions. observations: OBS_KEYS arrays with leading dim T + 1.
    extra_obs: the raw model observations [T+1, ...], kept for the no_kv_cache mode.
    robot: which of the actor's simulated robots ran it (None: not recorded).
    """
    k, v, mask = contexts
    if not isinstance(steps, EpisodeSteps):
        raise TypeError(f"steps must be a stream.buffers.EpisodeSteps, got {type(steps).__name__}")
    cols = steps.arrays()
    t = len(cols["a_exec"])
    if t == 0:
        raise ValueError("cannot commit an empty episode")
    for key, val in cols.items():
        if len(val) != t:
            raise ValueError(f"steps.{key} must have leading dim {t}")
    for key in OBS_KEYS:
        if key not in observations or len(observations[key]) != t + 1:
            raise ValueError(f"observations[{key!r}] must have leading dim {t + 1} (T + 1)")
    if np.asarray(mask).shape[0] != t + 1:
        raise ValueError(f"contexts must cover T + 1 = {t + 1} observations, got {np.asarray(mask).shape[0]}")
    for key in ("a_exec", "a_prop", "rewards", "a_bc"):
        if key in cols and not np.all(np.isfinite(cols[key])):
            raise ValueError(f"steps.{key} contains NaN or inf; the episode is not committed")
    records, cmask = codec.encode(k, v, mask)
    ids = store.put(records)  # durable before the episode that references it
    c = correction_flags_of(
        cols["a_exec"], cols["a_prop"], cols["intervened"], dims=critic_dims, steps=critic_steps, eps=eps
    )
    arrays = {
        "ctx_id": ids[:-1],
        "next_ctx_id": ids[1:],
        "ctx_mask": cmask[:-1],
        "next_ctx_mask": cmask[1:],
        "feat": observations["feat"][:-1],
        "feat_next": observations["feat"][1:],
        "state": observations["state"][:-1],
        "state_next": observations["state"][1:],
        "c": c,
        "success": np.full((t,), float(success), np.float32),
        **cols,
    }
    if robot is not None:
        arrays["robot"] = np.full((t,), int(robot), np.int32)
    if extra_obs is not None:
        if not isinstance(extra_obs, Observation):
            raise TypeError(f"extra_obs must be an acob.types.Observation, got {type(extra_obs).__name__}")
        for name, val in extra_obs.arrays().items():
            val = np.asarray(val)
            if len(val) != t + 1:
                raise ValueError(f"extra_obs.{name} must have leading dim {t + 1} (T + 1)")
            arrays[_RAW[name]], arrays[_RAW_NEXT[name]] = val[:-1], val[1:]
    return log.write(arrays)


def chunk_returns(rewards: np.ndarray, done: np.ndarray, gamma: float) -> np.ndarray:
    """Monte Carlo return of each decision of one episode, discounted as the chunk TD target
    (losses.td_target) discounts: G_t = sum_h gamma^h r_{t,h} + gamma^He (1 - d_t) G_{t+1},
    G_T = 0. rewards [T, He], done [T] -> G [T] (float32). A truncated episode's returns are
    what it reached: the lower bound Cal-QL calibrates with."""
    rewards = np.asarray(rewards, np.float64)
    done = np.asarray(done, np.float64)
    if rewards.ndim != 2 or done.shape != rewards.shape[:1]:
        raise ValueError(f"rewards must be [T, He] and done [T], got {rewards.shape} and {done.shape}")
    he = rewards.shape[1]
    ret = rewards @ gamma ** np.arange(he)
    out, g = np.zeros(len(ret)), 0.0
    for t in range(len(ret) - 1, -1, -1):
        g = ret[t] + gamma**he * (1.0 - done[t]) * g
        out[t] = g
    return out.astype(np.float32)


class ReplayBuffer:
    """R in memory (transition arrays in commit order) with C as the indices where c_t = 1.

    Each episode also gets its ``mc_return`` column (``chunk_returns`` with ``gamma``: derived
    from the stored rewards, so every committed episode has it and none stores it)."""

    def __init__(self, gamma: float = ACoBConfig.gamma):
        self.gamma = float(gamma)
        # Prefetch workers sample while the learner thread ingests new episodes.
        self.lock = threading.RLock()
        self._cols: dict[str, np.ndarray] = {}
        self.size = 0
        self._corr: list[np.ndarray] = []
        self._corr_cat = np.zeros((0,), np.int64)
        self.episodes = 0

    def add(self, ep: dict[str, np.ndarray]) -> None:
        with self.lock:
            self._add(ep)

    def _add(self, ep: dict[str, np.ndarray]) -> None:
        t = len(ep["ctx_id"])
        ep = {k: v for k, v in ep.items() if k not in PROVENANCE_KEYS}
        ep["mc_return"] = chunk_returns(ep["rewards"], ep["done"], self.gamma)
        # Columns episodes committed before they existed lack: BC imitates what was executed, and
        # no episode was truncated.
        if "a_exec" in ep:
            ep.setdefault("a_bc", ep["a_exec"])
        ep.setdefault("truncated", np.zeros((t,), np.float32))
        ep.setdefault("takeover", np.zeros((t,), np.float32))
        if self._cols and set(ep) != set(self._cols):
            raise ValueError(f"episode fields {sorted(ep)} differ from the buffer's {sorted(self._cols)}")
        for key, val in ep.items():
            col = self._cols.get(key)
            if col is None or col.shape[0] < self.size + t:
                cap = max(2 * (self.size + t), 1024)
                new = np.zeros((cap,) + val.shape[1:], val.dtype)
                if col is not None:
                    new[: self.size] = col[: self.size]
                self._cols[key] = col = new
            col[self.size : self.size + t] = val
        self._corr.append(self.size + np.flatnonzero(ep["c"] > 0))
        self._corr_cat = np.concatenate(self._corr)
        self.size += t
        self.episodes += 1

    @property
    def corrections(self) -> np.ndarray:
        return self._corr_cat

    def take(self, idx, keys=None) -> dict[str, np.ndarray]:
        idx = np.asarray(idx)
        with self.lock:
            if idx.size and (idx.min() < 0 or idx.max() >= self.size):
                raise IndexError(f"replay indices out of range [0, {self.size})")
            return {k: v[idx] for k, v in self._cols.items() if keys is None or k in keys}

    def keys(self):
        return tuple(self._cols)

    def observations(self, idx) -> tuple[Observation, Observation]:
        """Raw model observations of transitions ``idx`` and of their successors (runs that keep
        them: the no_kv_cache mode)."""
        names = [n for n, col in _RAW.items() if col in self._cols]
        if not names:
            raise KeyError("this run keeps no raw observations (ActorConfig.keep_observations)")
        cols = self.take(idx, keys={_RAW[n] for n in names} | {_RAW_NEXT[n] for n in names})
        return (Observation(**{n: cols[_RAW[n]] for n in names}), Observation(**{n: cols[_RAW_NEXT[n]] for n in names}))
