"""Policy-state synchronisation: publish the LoRA subspace, swap it atomically in the actor.

Only the trainable subspace theta crosses the process boundary, as a flat
``{path: array}`` map with a version number; nothing is pickled. The default
transport is a directory of versioned ``.npz`` files written by
write-then-rename plus a ``LATEST`` pointer: on one host point it at
``/dev/shm`` for shared memory, or at the run directory so a restarted actor
reloads the latest policy. ``PolicyTransport`` is the narrow interface a
networked transport implements.
"""

from __future__ import annotations

import os
import re
import threading
import time
from collections.abc import Callable
from typing import Protocol

import jax
import numpy as np

from acob.atomic import atomic_open, atomic_write

__all__ = ["PolicyTransport", "FileTransport", "flatten", "unflatten", "PolicyPublisher", "PolicySubscriber"]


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


class PolicyTransport(Protocol):
    def publish(self, version: int, flat: dict[str, np.ndarray]) -> None: ...

    def latest_version(self) -> int | None: ...

    def fetch(self, version: int) -> dict[str, np.ndarray]: ...


_VER = re.compile(r"^policy_(\d{10})\.npz$")


class FileTransport:
    def __init__(self, directory: str, keep: int = 3):
        self.dir = directory
        self.keep = keep
        os.makedirs(directory, exist_ok=True)

    def publish(self, version: int, flat: dict[str, np.ndarray]) -> None:
        final = os.path.join(self.dir, f"policy_{version:010d}.npz")
        with atomic_open(final, "wb", tmp_name=f".tmp_{version:010d}_{os.getpid()}.npz") as f:
            np.savez(f, **flat)
        # The pointer last: LATEST only ever names a complete file.
        atomic_write(os.path.join(self.dir, "LATEST"), str(version), tmp_name=f".LATEST.{os.getpid()}")
        for old in sorted(self._versions())[: -self.keep]:
            try:
                os.remove(os.path.join(self.dir, f"policy_{old:010d}.npz"))
            except FileNotFoundError:
                pass

    def _versions(self):
        return [int(m.group(1)) for f in os.listdir(self.dir) if (m := _VER.match(f))]

    def latest_version(self) -> int | None:
        try:
            with open(os.path.join(self.dir, "LATEST")) as f:
                return int(f.read().strip())
        except (FileNotFoundError, ValueError):
            return None

    def fetch(self, version: int) -> dict[str, np.ndarray]:
        with np.load(os.path.join(self.dir, f"policy_{version:010d}.npz"), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}


class PolicyPublisher:
    """Learner side: publishes asynchronously, so an update never waits on the transport."""

    def __init__(self, transport: PolicyTransport):
        self.transport = transport
        self._thread: threading.Thread | None = None
        self.last_published: int | None = None

    def publish(self, version: int, pure_lora: dict, *, block: bool = False) -> None:
        flat = flatten(jax.device_get(pure_lora))  # host copy now; the learner may donate its buffers next
        if self._thread is not None:
            self._thread.join()
        self._thread = threading.Thread(target=self._send, args=(version, flat), daemon=True)
        self._thread.start()
        if block:
            self._thread.join()

    def _send(self, version, flat):
        self.transport.publish(version, flat)
        self.last_published = version

    def close(self):
        if self._thread is not None:
            self._thread.join()


class PolicySubscriber:
    """Actor side: a background thread receives new versions, places them on device and swaps
    the active (version, params) under a lock, so inference never sees a mix of two versions."""

    def __init__(self, transport: PolicyTransport, place: Callable[[dict], object], *, poll_s: float = 0.05,
                 initial: tuple[int, object] | None = None):
        self.transport, self._place, self._poll = transport, place, poll_s
        self._lock = threading.Lock()
        self._active = initial
        self._stop = threading.Event()
        self.swap_latency_s: list[float] = []
        self._thread = threading.Thread(target=self._loop, daemon=True, name="policy-subscriber")
        self._thread.start()

    def _loop(self):
        while not self._stop.is_set():
            self.poll_once()
            self._stop.wait(self._poll)

    def poll_once(self) -> bool:
        version = self.transport.latest_version()
        current = None if self._active is None else self._active[0]
        if version is None or (current is not None and version <= current):
            return False
        t0 = time.perf_counter()
        try:
            flat = self.transport.fetch(version)
        except FileNotFoundError:  # superseded while we looked; the next poll gets the newer one
            return False
        params = self._place(unflatten(flat))
        with self._lock:
            self._active = (version, params)
        self.swap_latency_s.append(time.perf_counter() - t0)
        return True

    def active(self):
        """(version, params) of the active policy; one consistent pair, read under the lock."""
        with self._lock:
            return self._active

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
