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

import os
import re
import threading

import numpy as np

from acob.atomic import atomic_open
from stream.codec import ContextCodec
from stream.context_store import ContextStore

__all__ = ["STEP_KEYS", "commit_episode", "ExperienceLog", "ReplayBuffer", "correction_flags_np"]

# Per-transition arrays an actor hands to commit_episode (leading dim T).
STEP_KEYS = ("a_exec", "a_prop", "intervened", "rewards", "done")
# Optional per-transition arrays: control periods executed by each decision (robot time and
# intervention counts in low-level steps are then exact, also after a restart).
OPTIONAL_STEP_KEYS = ("n_exec",)
# Per-observation arrays (leading dim T + 1: every step's observation and the final successor).
OBS_KEYS = ("feat", "state")
_EP = re.compile(r"^ep_(\d{8})\.npz$")


def correction_flags_np(a_exec, a_prop, intervened, critic_dims, eps, critic_steps=None):
    """c_t on critic representations (numpy twin of acob.losses.correction_flags): the first
    ``critic_steps`` steps (None: all) of the active dims ``critic_dims``."""
    d = np.asarray(critic_dims)
    diff = (np.asarray(a_exec)[:, :critic_steps, d] - np.asarray(a_prop)[:, :critic_steps, d]).reshape(
        len(a_exec), -1)
    return ((np.asarray(intervened) > 0) & (np.linalg.norm(diff, axis=-1) > eps)).astype(np.float32)


class ExperienceLog:
    """The durable history: ``run_dir/episodes/ep_XXXXXXXX.npz`` in commit order."""

    def __init__(self, run_dir: str):
        self.dir = os.path.join(run_dir, "episodes")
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

    def read(self, index: int) -> dict[str, np.ndarray]:
        with np.load(os.path.join(self.dir, f"ep_{index:08d}.npz"), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def new_episodes(self):
        """Episodes not yet returned by this reader, in order (recovery and live tailing)."""
        for i in self.indices():
            if i not in self._seen:
                self._seen.add(i)
                yield i, self.read(i)


def commit_episode(log: ExperienceLog, store: ContextStore, codec: ContextCodec, *, contexts, steps: dict,
                   observations: dict, success: bool, critic_dims, eps: float, extra_obs: dict | None = None,
                   critic_steps: int | None = None) -> int:
    """Commits one episode (Algorithm 1: attach y_suc, append to R, C and K). Returns its index.

    contexts: (k, v [L, T+1, Tp, Hkv, Dh], mask [T+1, Tp]) for every observation and the final successor.
    steps: STEP_KEYS arrays with leading dim T. observations: OBS_KEYS arrays with leading dim T + 1.
    extra_obs: raw observations [T+1, ...] kept for the no_kv_cache mode (keys prefixed ``obs/``).
    """
    k, v, mask = contexts
    t = len(steps["a_exec"])
    if t == 0:
        raise ValueError("cannot commit an empty episode")
    for key in STEP_KEYS + tuple(k for k in OPTIONAL_STEP_KEYS if k in steps):
        if key not in steps or len(steps[key]) != t:
            raise ValueError(f"steps[{key!r}] must have leading dim {t}")
    for key in OBS_KEYS:
        if key not in observations or len(observations[key]) != t + 1:
            raise ValueError(f"observations[{key!r}] must have leading dim {t + 1} (T + 1)")
    if np.asarray(mask).shape[0] != t + 1:
        raise ValueError(f"contexts must cover T + 1 = {t + 1} observations, got {np.asarray(mask).shape[0]}")
    for key in ("a_exec", "a_prop", "rewards"):
        if not np.all(np.isfinite(steps[key])):
            raise ValueError(f"steps[{key!r}] contains NaN or inf; the episode is not committed")
    records, cmask = codec.encode(k, v, mask)
    ids = store.put(records)  # durable before the episode that references it
    c = correction_flags_np(steps["a_exec"], steps["a_prop"], steps["intervened"], critic_dims, eps, critic_steps)
    arrays = {
        "ctx_id": ids[:-1], "next_ctx_id": ids[1:], "ctx_mask": cmask[:-1], "next_ctx_mask": cmask[1:],
        "feat": observations["feat"][:-1], "feat_next": observations["feat"][1:],
        "state": observations["state"][:-1], "state_next": observations["state"][1:],
        "c": c, "success": np.full((t,), float(success), np.float32),
        **{key: np.asarray(steps[key]) for key in STEP_KEYS},
        **{key: np.asarray(steps[key]) for key in OPTIONAL_STEP_KEYS if key in steps},
    }
    for key, val in (extra_obs or {}).items():
        val = np.asarray(val)
        arrays[f"obs/{key}"] = val[:-1]
        arrays[f"obs_next/{key}"] = val[1:]
    return log.write(arrays)


class ReplayBuffer:
    """R in memory (transition arrays in commit order) with C as the indices where c_t = 1."""

    def __init__(self):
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
            col[self.size: self.size + t] = val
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
