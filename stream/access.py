"""Experience-context access: sampling, objective-aligned retrieval and background prefetch.

Sampling (Algorithm 1): B/2 from a sliding window over R whose size is a byte
budget (what the page cache can hold, so reads stay warm), and B/2 uniformly
from all of C. Retrieval is objective-aligned: a critic batch fetches only
successor contexts z_{t+1} (the TD bootstrap), an actor batch also the current
z_t; the ids of both halves are merged and deduplicated into one batched read.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import threading
import time
from collections.abc import Callable

import numpy as np

from acob.types import Transition
from acob.vla import Context
from stream.buffers import ReplayBuffer
from stream.codec import ContextCodec
from stream.context_store import ContextStore

__all__ = [
    "default_budget_bytes",
    "window_transitions",
    "learner_can_start",
    "Sampler",
    "observation_batch",
    "retrieve",
    "Prefetcher",
    "AccessStats",
]

# Transition fields that come straight from the replay columns (the rest: contexts, masks, obs).
_COLUMNS = tuple(
    f.name
    for f in dataclasses.fields(Transition)
    if f.name not in ("rl_mask", "ctx", "ctx_next", "obs", "obs_next", "from_c")
)


def default_budget_bytes(fraction: float = 0.5) -> int:
    """A page-cache-sized byte budget: ``fraction`` of the host's available memory."""
    try:
        import psutil

        return int(psutil.virtual_memory().available * fraction)
    except ImportError:  # pragma: no cover - psutil comes with orbax
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") * fraction)


def window_transitions(budget_bytes: int, record_nbytes: int, batch: int) -> int:
    """Transitions in the window: each new transition brings about one new context record."""
    return max(int(budget_bytes // max(record_nbytes, 1)), batch)


def learner_can_start(transitions: int, corrections: int, batch: int) -> bool:
    """Algorithm 1: the learner starts once |R| >= B and |C| >= B (the learner's sampler and the
    actor's lockstep gate ask the same question of the same committed episodes)."""
    return transitions >= batch and corrections >= batch


@dataclasses.dataclass
class Sampler:
    """Index sampler over R (window or full history) and C (uniform over all)."""

    replay: ReplayBuffer
    batch: int
    window: int | None  # None: uniform over the whole history (the disk_full_random mode)
    rng: np.random.Generator
    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False)  # workers share rng

    def ready(self) -> bool:
        return learner_can_start(self.replay.size, len(self.replay.corrections), self.batch)

    def sample(self) -> np.ndarray:
        with self.replay.lock:
            n, corr = self.replay.size, self.replay.corrections
        half = self.batch // 2
        lo = 0 if self.window is None else max(0, n - self.window)
        with self._lock:
            r = self.rng.integers(lo, n, self.batch - half)
            c = corr[self.rng.integers(0, len(corr), half)] if len(corr) else self.rng.integers(lo, n, half)
        return np.concatenate([r, c])

    def from_c(self) -> np.ndarray:
        """[B] 1 for the rows of a ``sample()`` drawn from C (its last B // 2), 0 for R's."""
        return (np.arange(self.batch) >= self.batch - self.batch // 2).astype(np.float32)


@dataclasses.dataclass
class AccessStats:
    bytes_read: int = 0
    reads: int = 0
    assemble_s: float = 0.0
    batches: int = 0


def observation_batch(
    replay: ReplayBuffer, idx: np.ndarray, stats: AccessStats | None = None, from_c: np.ndarray | None = None
) -> Transition:
    """Host batch with raw observations instead of contexts (the no_kv_cache mode: the learner
    re-encodes them with its prefix weights). ``from_c``: as ``retrieve``'s."""
    t0 = time.perf_counter()
    cols = replay.take(idx, keys=_COLUMNS)
    obs, obs_next = replay.observations(idx)
    out = Transition(**cols, rl_mask=np.ones(len(idx), np.float32), obs=obs, obs_next=obs_next, from_c=from_c)
    if stats is not None:
        stats.assemble_s += time.perf_counter() - t0
        stats.batches += 1
    return out


def retrieve(
    replay: ReplayBuffer,
    idx: np.ndarray,
    store: ContextStore,
    codec: ContextCodec,
    *,
    need_current: bool,
    dedup: bool = True,
    with_obs: bool = False,
    stats: AccessStats | None = None,
    from_c: np.ndarray | None = None,
) -> Transition:
    """Host batch (numpy leaves) for transitions ``idx``.

    ``need_current`` adds z_t (actor batches); ``dedup=False`` reads each context separately
    as the naive_context_access mode does. ``with_obs`` adds raw observations (no_kv_cache).
    ``from_c`` ([B], ``Sampler.from_c``): which rows were drawn from C.
    """
    t0 = time.perf_counter()
    cols = replay.take(idx)
    out = {k: cols[k] for k in _COLUMNS}
    out["rl_mask"] = np.ones(len(idx), np.float32)
    out["from_c"] = None if from_c is None else np.asarray(from_c, np.float32)
    wanted = [("ctx_next", cols["next_ctx_id"], cols["next_ctx_mask"])]
    if need_current:
        wanted.append(("ctx", cols["ctx_id"], cols["ctx_mask"]))
    before = store.bytes_read
    if dedup:
        all_ids = np.concatenate([w[1] for w in wanted])
        uniq, inv = np.unique(all_ids, return_inverse=True)
        recs = store.get(uniq)[inv]
        parts, off = [], 0
        for name, ids, mask in wanted:
            parts.append((name, recs[off : off + len(ids)], mask))
            off += len(ids)
    else:
        parts = [(name, np.stack([store.get([i])[0] for i in ids]), mask) for name, ids, mask in wanted]
    for name, recs, mask in parts:
        k, v, m = codec.decode(recs, mask)
        out[name] = Context(k=k, v=v, mask=m)
    if with_obs:
        out["obs"], out["obs_next"] = replay.observations(idx)
    if stats is not None:
        stats.bytes_read += store.bytes_read - before
        stats.reads += 1
        stats.assemble_s += time.perf_counter() - t0
        stats.batches += 1
    return Transition(**out)


class Prefetcher:
    """CPU workers assemble host batches; a device worker places them; the learner pops.

    ``make_host_batch()`` runs on ``workers`` threads (I/O and numpy release the GIL),
    ``place(host_batch)`` on one device thread (e.g. jax.device_put with the learner's
    sharding). ``get()`` returns the next placed batch and accounts the time it blocked.
    """

    def __init__(
        self, make_host_batch: Callable[[], dict], place: Callable[[dict], dict], *, depth: int = 2, workers: int = 2
    ):
        self._make, self._place = make_host_batch, place
        self._host: queue.Queue = queue.Queue(maxsize=depth)
        self._dev: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self.wait_s = 0.0
        self._threads = [
            threading.Thread(target=self._host_loop, daemon=True, name=f"prefetch-cpu-{i}") for i in range(workers)
        ]
        self._threads.append(threading.Thread(target=self._device_loop, daemon=True, name="prefetch-device"))
        for th in self._threads:
            th.start()

    def _put(self, q, item):
        while not self._stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _host_loop(self):
        try:
            while not self._stop.is_set():
                self._put(self._host, self._make())
        except BaseException as e:  # surfaced to the learner on its next get()
            self._error = e
            self._stop.set()

    def _device_loop(self):
        try:
            while not self._stop.is_set():
                try:
                    item = self._host.get(timeout=0.1)
                except queue.Empty:
                    continue
                self._put(self._dev, self._place(item))
        except BaseException as e:
            self._error = e
            self._stop.set()

    def get(self, timeout: float = 600.0):
        t0 = time.perf_counter()
        deadline = t0 + timeout
        while True:
            if self._error is not None:
                raise RuntimeError(f"prefetch worker failed: {self._error!r}") from self._error
            try:
                item = self._dev.get(timeout=0.05)
                break
            except queue.Empty:
                if time.perf_counter() > deadline:
                    raise TimeoutError(f"no batch within {timeout}s") from None
        self.wait_s += time.perf_counter() - t0
        return item

    def close(self):
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5)
