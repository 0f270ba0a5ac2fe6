"""Policy-state synchronisation: publish the LoRA subspace, swap it atomically in the actor.

Only the trainable subspace theta crosses the process boundary, as a flat
``{path: array}`` map with a version; nothing is pickled. The default
transport is a directory of versioned ``.npz`` files written by
write-then-rename plus a ``LATEST`` pointer: on one host point it at
``/dev/shm`` for shared memory, or at the run directory so a restarted actor
reloads the latest policy. ``PolicyTransport`` is the narrow interface a
networked transport implements.

Versions never go back. A version is (learner epoch, update step); a learner
that starts (or resumes, perhaps from a checkpoint older than its last
publication) takes the epoch after the newest published one, so its first
publication supersedes everything before it. Each file carries a blake2b
checksum of its arrays; the publisher refuses non-finite parameters, and the
subscriber skips (and logs) a corrupt or non-finite publication and keeps
polling, so a later good one still arrives.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import threading
import time
import zipfile
from collections.abc import Callable
from typing import NamedTuple, Protocol

import jax
import numpy as np

from acob.atomic import atomic_open, atomic_write

__all__ = [
    "PolicyVersion",
    "PolicyTransport",
    "FileTransport",
    "CorruptPolicy",
    "flatten",
    "unflatten",
    "checksum",
    "PolicyPublisher",
    "PolicySubscriber",
    "make_placer",
]


class PolicyVersion(NamedTuple):
    """(learner epoch, update step), ordered as a tuple: any publication of a later epoch
    supersedes every one of an earlier epoch, whatever its step."""

    epoch: int
    step: int

    def __str__(self) -> str:
        return f"{self.epoch}:{self.step}"


class CorruptPolicy(ValueError):
    """A publication that cannot be used: unreadable, failing its checksum, or non-finite."""


_BF16 = "::bfloat16"  # npz has no bfloat16: such leaves travel as uint16 bits under a tagged name


def flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for key, val in tree.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(val, dict):
            out.update(flatten(val, name))
        else:
            arr = np.asarray(val)
            if arr.dtype.name == "bfloat16":
                out[name + _BF16] = arr.view(np.uint16)
            else:
                out[name] = arr
    return out


def unflatten(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for name, val in flat.items():
        if name.endswith(_BF16):
            import ml_dtypes

            name, val = name[: -len(_BF16)], np.asarray(val).view(ml_dtypes.bfloat16)
        node = tree
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = val
    return tree


def checksum(flat: dict[str, np.ndarray]) -> np.ndarray:
    """blake2b over every array's name, dtype, shape and bytes (sorted by name), as uint8[32]."""
    h = hashlib.blake2b(digest_size=32)
    for name in sorted(flat):
        a = np.ascontiguousarray(flat[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return np.frombuffer(h.digest(), np.uint8)


def nonfinite_leaves(flat: dict[str, np.ndarray]) -> list[str]:
    """Names of floating-point arrays holding NaN or inf (bfloat16 leaves are viewed back first)."""
    bad = []
    for name, val in flat.items():
        a = np.asarray(val)
        if name.endswith(_BF16):
            import ml_dtypes

            a = a.view(ml_dtypes.bfloat16).astype(np.float32)
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            bad.append(name)
    return bad


class PolicyTransport(Protocol):
    def publish(self, version: PolicyVersion, flat: dict[str, np.ndarray]) -> None: ...

    def latest_version(self) -> PolicyVersion | None: ...

    def fetch(self, version: PolicyVersion) -> dict[str, np.ndarray]: ...


_VER = re.compile(r"^policy_(\d{6})_(\d{10})\.npz$")
_CHECKSUM = "__blake2b__"  # the reserved array name of a file's checksum


class FileTransport:
    def __init__(self, directory: str, keep: int = 3):
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.dir = directory
        self.keep = keep
        os.makedirs(directory, exist_ok=True)

    def path(self, version: PolicyVersion) -> str:
        """The file of ``version``."""
        return os.path.join(self.dir, f"policy_{version.epoch:06d}_{version.step:010d}.npz")

    def publish(self, version: PolicyVersion, flat: dict[str, np.ndarray]) -> None:
        version = PolicyVersion(*version)
        if _CHECKSUM in flat:
            raise ValueError(f"{_CHECKSUM!r} is a reserved policy array name")
        tag = f"{version.epoch:06d}_{version.step:010d}_{os.getpid()}"
        with atomic_open(self.path(version), "wb", tmp_name=f".tmp_{tag}.npz") as f:
            np.savez(f, **flat, **{_CHECKSUM: checksum(flat)})
        start = os.path.join(self.dir, f"START_{version.epoch:06d}")
        if not os.path.exists(start):  # the step an epoch began at: pin_step tells a resume from a prune
            atomic_write(start, str(version.step), tmp_name=f".START.{tag}")
        # The pointer last: LATEST only ever names a complete file.
        atomic_write(os.path.join(self.dir, "LATEST"), f"{version.epoch} {version.step}", tmp_name=f".LATEST.{tag}")
        for old in sorted(self.versions())[: -self.keep]:  # (epoch, step) order: the newest is always kept
            try:
                os.remove(self.path(old))
            except FileNotFoundError:
                pass

    def versions(self) -> list[PolicyVersion]:
        """The versions whose files are present (pruning keeps the newest ``keep``)."""
        return [PolicyVersion(int(m.group(1)), int(m.group(2))) for f in os.listdir(self.dir) if (m := _VER.match(f))]

    def epoch_start(self, epoch: int) -> int | None:
        """The step of ``epoch``'s first publication (None if unknown)."""
        try:
            with open(os.path.join(self.dir, f"START_{int(epoch):06d}")) as f:
                return int(f.read())
        except (FileNotFoundError, ValueError):
            return None

    def latest_version(self) -> PolicyVersion | None:
        try:
            with open(os.path.join(self.dir, "LATEST")) as f:
                epoch, step = f.read().split()
            return PolicyVersion(int(epoch), int(step))
        except (FileNotFoundError, ValueError):
            return None

    def fetch(self, version: PolicyVersion) -> dict[str, np.ndarray]:
        """The arrays of ``version``; FileNotFoundError if pruned, CorruptPolicy if unreadable or
        its checksum does not match."""
        path = self.path(PolicyVersion(*version))
        try:
            with np.load(path, allow_pickle=False) as z:
                flat = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
            raise CorruptPolicy(f"{path}: unreadable ({type(e).__name__}: {e})") from None
        stored = flat.pop(_CHECKSUM, None)
        if stored is None or not np.array_equal(stored, checksum(flat)):
            raise CorruptPolicy(f"{path}: checksum mismatch" if stored is not None else f"{path}: no checksum")
        return flat


class PolicyPublisher:
    """Learner side: publishes asynchronously, so an update never waits on the transport.

    It takes the epoch after the transport's newest publication (0 on a fresh run), so what a
    restarted learner publishes supersedes what it published before, whatever step it resumed at.
    """

    def __init__(self, transport: PolicyTransport, dtype: str | None = None):
        """``dtype`` (e.g. the model's activation dtype "bfloat16"): floating-point leaves are cast to it
        on the device before they are copied out, so fewer bytes cross to the actor. The expert casts
        its LoRA factors to the activation dtype anyway, so publishing in it loses nothing it uses."""
        self.transport = transport
        self.dtype = None if dtype is None else np.dtype(jax.numpy.dtype(dtype))
        newest = transport.latest_version()
        self.epoch = 0 if newest is None else newest.epoch + 1
        self._thread: threading.Thread | None = None
        self.last_published: PolicyVersion | None = None

    def publish(self, step: int, pure_lora: dict, *, block: bool = False) -> PolicyVersion:
        """Publishes the LoRA state of update ``step``; raises FloatingPointError (publishing
        nothing) if any parameter is NaN or inf."""
        if self.dtype is not None:
            pure_lora = jax.tree.map(
                lambda x: x.astype(self.dtype) if jax.numpy.issubdtype(x.dtype, jax.numpy.floating) else x, pure_lora
            )
        flat = flatten(jax.device_get(pure_lora))  # host copy now; the learner may donate its buffers next
        bad = nonfinite_leaves(flat)
        if bad:
            raise FloatingPointError(
                f"refusing to publish the policy of update {step}: non-finite LoRA "
                f"parameters in {bad[:3]}{' ...' if len(bad) > 3 else ''}"
            )
        version = PolicyVersion(self.epoch, int(step))
        if self._thread is not None:
            self._thread.join()
        self._thread = threading.Thread(target=self._send, args=(version, flat), daemon=True)
        self._thread.start()
        if block:
            self._thread.join()
        return version

    def _send(self, version, flat):
        self.transport.publish(version, flat)
        self.last_published = version

    def close(self):
        if self._thread is not None:
            self._thread.join()


class PolicySubscriber:
    """Actor side: a background thread receives new versions, places them on device and swaps
    the active (version, params) under a lock, so inference never sees a mix of two versions."""

    def __init__(
        self,
        transport: PolicyTransport,
        place: Callable[[dict], object],
        *,
        poll_s: float = 0.05,
        initial: tuple[PolicyVersion, object] | None = None,
        log: Callable[[str], None] = print,
    ):
        self.transport, self._place, self._poll, self._log = transport, place, poll_s, log
        self._lock = threading.Lock()
        self._active = initial
        self._follow = True  # swap to each newer publication (False once pin_step chose one)
        self.rejected: list[tuple[PolicyVersion, str]] = []  # skipped publications and why
        self._stop = threading.Event()
        self.swap_latency_s: list[float] = []
        self._thread = threading.Thread(target=self._loop, daemon=True, name="policy-subscriber")
        self._thread.start()

    def _loop(self):
        while not self._stop.is_set():
            self.poll_once()
            self._stop.wait(self._poll)

    def poll_once(self) -> bool:
        if not self._follow:
            return False
        version = self.transport.latest_version()
        current = None if self._active is None else self._active[0]
        if version is None or (current is not None and version <= current):
            return False
        if any(version == v for v, _ in self.rejected):
            return False
        t0 = time.perf_counter()
        try:
            flat = self._fetch(version)
        except FileNotFoundError:  # superseded while we looked; the next poll gets the newer one
            return False
        except CorruptPolicy as e:  # keep acting with the current version; a later one may be good
            self.rejected.append((version, str(e)))
            self._log(f"actor: skipped policy version {version}: {e}")
            return False
        params = self._place(unflatten(flat))
        with self._lock:
            if not self._follow:  # pin_step chose a version while this poll was fetching: keep it
                return False
            self._active = (version, params)
        self.swap_latency_s.append(time.perf_counter() - t0)
        return True

    def _fetch(self, version: PolicyVersion) -> dict[str, np.ndarray]:
        """The arrays of ``version``; CorruptPolicy if unreadable or non-finite."""
        flat = self.transport.fetch(version)
        bad = nonfinite_leaves(flat)
        if bad:
            raise CorruptPolicy(f"non-finite parameters in {bad[:3]}")
        return flat

    def pin_step(self, step: int) -> bool:
        """Makes the publication of update ``step`` (of the newest epoch that has one) the active
        version and stops following newer ones; True once it is active. A learner resumed from a
        checkpoint past ``step`` published it in an earlier epoch or not at all: then the newest
        epoch's first version after it. False while neither is there (the learner is not yet at it).
        Needs a transport that lists its versions (``FileTransport``)."""
        with self._lock:
            self._follow = False  # under the lock: a poll in flight cannot swap after this
            current = self._active
        if current is not None and current[0].step == step:
            return True
        present = sorted(self.transport.versions())
        exact = [v for v in present if v.step == step]
        newest = [v for v in present if v.epoch == present[-1].epoch] if present else []
        later = [v for v in newest if v.step > step]
        if exact:
            choice = exact[-1]
        elif later:
            began = self.transport.epoch_start(newest[0].epoch)
            if began is None or began <= step:  # it was published in this epoch and is gone
                raise RuntimeError(
                    f"actor: the policy of update {step} was pruned from {getattr(self.transport, 'dir', '?')} "
                    f"before this actor used it (the learner keeps too few versions for its lockstep_lag)"
                )
            choice = later[0]  # the learner resumed past it: the first version of its new epoch
        else:
            return False
        try:
            flat = self._fetch(choice)
        except FileNotFoundError:  # pruned while we looked
            return False
        except CorruptPolicy as e:
            raise CorruptPolicy(f"actor: the policy of update {step} ({choice}) cannot be used: {e}") from None
        params = self._place(unflatten(flat))
        with self._lock:
            self._active = (choice, params)
        return True

    def active(self):
        """(version, params) of the active policy; one consistent pair, read under the lock."""
        with self._lock:
            return self._active

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)


@functools.lru_cache(maxsize=8)
def _unpacker(shapes: tuple, dtypes: tuple):
    """The jitted unpack (split, reshape, cast) of one LoRA layout, one per process: an actor built
    again (a benchmark's next pass, a restarted actor thread) compiles nothing again. One compile
    per dtype layout of the received buffers (one in practice)."""
    sizes = [int(np.prod(s)) for s in shapes]

    def _unpack(bufs, groups):
        out, cursor = [], {}
        for shape, size, dtype, g in zip(shapes, sizes, dtypes, groups):
            start = cursor.get(g, 0)
            out.append(jax.lax.slice_in_dim(bufs[g], start, start + size).reshape(shape).astype(dtype))
            cursor[g] = start + size
        return out

    return jax.jit(_unpack, static_argnums=1)


def make_placer(like) -> Callable[[dict], object]:
    """The actor's ``place`` for ``PolicySubscriber``: a received ``{path: array}`` tree (any float
    dtype) -> a state shaped and typed like ``like`` on the device, through one host-to-device copy
    of one flat buffer per dtype and one jitted unpack (split, reshape, cast), instead of one copy
    per leaf."""
    from flax import nnx

    from acob.lora import from_pure, to_pure

    pure_like = to_pure(like) if isinstance(like, nnx.State) else like
    leaves_like, tree = jax.tree.flatten(pure_like)
    shapes = [tuple(x.shape) for x in leaves_like]
    unpack = _unpacker(tuple(shapes), tuple(np.dtype(x.dtype).name for x in leaves_like))

    def place(pure: dict):
        leaves = jax.tree.leaves(pure)
        if len(leaves) != len(leaves_like) or any(np.shape(a) != s for a, s in zip(leaves, shapes)):
            raise CorruptPolicy("received policy does not match the actor's LoRA shapes")
        groups = tuple(np.asarray(a).dtype.name for a in leaves)
        bufs = {
            g: np.concatenate([np.asarray(a).reshape(-1) for a, gg in zip(leaves, groups) if gg == g])
            for g in dict.fromkeys(groups)
        }
        placed = jax.tree.unflatten(tree, unpack(jax.device_put(bufs), groups))
        return from_pure(like, placed) if isinstance(like, nnx.State) else placed

    return place


def latest_lora(policy_dir: str, like):
    """(version, LoRA state shaped like ``like`` on the device) of the newest policy published in
    ``policy_dir``; FileNotFoundError naming the directory when none is."""
    from acob.lora import from_pure

    ft = FileTransport(policy_dir)
    v = ft.latest_version()
    if v is None:
        raise FileNotFoundError(f"no published policy in {policy_dir}")
    return v, jax.device_put(from_pure(like, unflatten(ft.fetch(v))))
