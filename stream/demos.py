"""The on-disk demonstration format (scripted experts, keyboard and master-arm teleoperation).

A demo directory holds:

    meta.json          {"format": 1, "task", "instruction", "action_size", "control_hz", "episodes"}
    norm_stats.json    openpi-style {key: {mean, std, q01, q99}} for "actions", "state", "privileged"
    ep_000000.npz ...  one file per episode, arrays only (np.load(..., allow_pickle=False)):
        state       [N+1, S]  q_t of Eq. 21 at every 15 Hz control step and after the last
        privileged  [N+1, P]  the task's privileged vector, same steps
        actions     [N, A]    the executed u_t (Eq. 21), env units
        intervened  [N]       1 where an operator's correction produced u_t (0 for pure demos)
        proposal    [N, A]    what the policy proposed at that step (= actions where none)
        executed    [N, A]    optional: what the robot executed where it differs from the label
                              ``actions`` (DART demonstrations: noisy commands, clean labels)
        success     []        episode success label
        images/NAME [N+1, h, w, 3] uint8, optional, one key per camera

Every file is written by write-then-rename; ``meta.json`` and ``norm_stats.json``
are rewritten at ``finalize`` from the episodes present, so a killed recorder
leaves a valid, shorter dataset.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np

from acob.atomic import atomic_open, atomic_write
from acob.normalize import NormStats, compute_stats, load_stats, save_stats

__all__ = ["DemoWriter", "load_demos", "demo_meta", "action_chunks", "FORMAT"]

FORMAT = 1
_EP = re.compile(r"^ep_(\d{6})\.npz$")
REQUIRED = ("state", "privileged", "actions", "intervened", "proposal", "success")


class DemoWriter:
    def __init__(self, directory: str, *, task: str, instruction: str, action_size: int, control_hz: float = 15.0):
        self.dir = directory
        os.makedirs(directory, exist_ok=True)
        self.meta = {
            "format": FORMAT,
            "task": task,
            "instruction": instruction,
            "action_size": int(action_size),
            "control_hz": float(control_hz),
        }
        existing = sorted(int(m.group(1)) for f in os.listdir(directory) if (m := _EP.match(f)))
        self._next = existing[-1] + 1 if existing else 0

    @property
    def next_index(self) -> int:
        """The index the next episode gets (after the highest already in the directory)."""
        return self._next

    def add_episode(
        self,
        *,
        state,
        privileged,
        actions,
        success,
        intervened=None,
        proposal=None,
        images: dict | None = None,
        executed=None,
    ) -> int:
        actions = np.asarray(actions, np.float32)
        n = len(actions)
        if actions.ndim != 2 or actions.shape[1] != self.meta["action_size"]:
            raise ValueError(f"actions must be [N, {self.meta['action_size']}], got {actions.shape}")
        state, privileged = np.asarray(state, np.float32), np.asarray(privileged, np.float32)
        for name, x in (("state", state), ("privileged", privileged)):
            if len(x) != n + 1:
                raise ValueError(f"{name} must have N + 1 = {n + 1} rows, got {len(x)}")
        if not (np.all(np.isfinite(actions)) and np.all(np.isfinite(state))):
            raise ValueError("episode contains NaN or inf; not saved")
        arrays = {
            "state": state,
            "privileged": privileged,
            "actions": actions,
            "intervened": np.zeros(n, np.float32) if intervened is None else np.asarray(intervened, np.float32),
            "proposal": actions if proposal is None else np.asarray(proposal, np.float32),
            "success": np.asarray(float(success), np.float32),
        }
        if executed is not None:
            executed = np.asarray(executed, np.float32)
            if executed.shape != actions.shape or not np.all(np.isfinite(executed)):
                raise ValueError(f"executed must be finite and shaped like actions {actions.shape}")
            arrays["executed"] = executed
        for cam, img in (images or {}).items():
            arrays[f"images/{cam}"] = np.asarray(img, np.uint8)
        index = self._next
        name = f"ep_{index:06d}.npz"
        with atomic_open(os.path.join(self.dir, name), "wb", tmp_name=f"{name}.tmp.{os.getpid()}.npz") as f:
            np.savez(f, **arrays)
        self._next += 1
        return index

    def finalize(self) -> dict[str, NormStats]:
        eps = load_demos(self.dir, check_meta=False)
        if not eps:
            raise ValueError(f"no episodes in {self.dir}")
        stats = {
            "actions": compute_stats(np.concatenate([e["actions"] for e in eps])),
            "state": compute_stats(np.concatenate([e["state"] for e in eps])),
            "privileged": compute_stats(np.concatenate([e["privileged"] for e in eps])),
        }
        save_stats(os.path.join(self.dir, "norm_stats.json"), stats)
        meta = dict(self.meta, episodes=len(eps), successes=int(sum(float(e["success"]) for e in eps)))
        atomic_write(os.path.join(self.dir, "meta.json"), json.dumps(meta, indent=1))  # last: marks it finalised
        return stats


def load_demos(directory: str, *, check_meta: bool = True) -> list[dict]:
    if check_meta and not os.path.exists(os.path.join(directory, "meta.json")):
        raise FileNotFoundError(f"{directory} is not a finalised demo directory (no meta.json)")
    out = []
    for f in sorted(os.listdir(directory)):
        if _EP.match(f):
            with np.load(os.path.join(directory, f), allow_pickle=False) as z:
                ep = {k: z[k] for k in z.files}
            missing = [k for k in REQUIRED if k not in ep]
            if missing:
                raise ValueError(f"{f} lacks {missing}")
            out.append(ep)
    return out


def demo_meta(directory: str) -> tuple[dict, dict[str, NormStats]]:
    with open(os.path.join(directory, "meta.json")) as f:
        meta = json.load(f)
    return meta, load_stats(os.path.join(directory, "norm_stats.json"))


def action_chunks(actions: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Chunk a_{i:i+H} for every step i, padded by repeating the last action; -> (chunks [N, H, A], valid [N, H])."""
    actions = np.asarray(actions)
    n = len(actions)
    idx = np.arange(n)[:, None] + np.arange(horizon)[None, :]
    valid = idx < n
    return actions[np.minimum(idx, n - 1)], valid
