"""openpi-style normalisation statistics and the quantile map to the model's [-1, 1] space.

    x_model = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1        (and its inverse)

Statistics are saved as ``norm_stats.json`` ({key: {mean, std, q01, q99, min, max}}) next to
the data and the checkpoint, written atomically. ``min``/``max`` are optional (files written
before they existed load with them unset).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from acob.atomic import atomic_write

__all__ = ["NormStats", "compute_stats", "save_stats", "load_stats"]


@dataclasses.dataclass(frozen=True)
class NormStats:
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    min: np.ndarray | None = None
    max: np.ndarray | None = None

    def normalize(self, x):
        return (np.asarray(x) - self.q01) / (self.q99 - self.q01 + 1e-6) * 2.0 - 1.0

    def unnormalize(self, y):
        return (np.asarray(y) + 1.0) / 2.0 * (self.q99 - self.q01 + 1e-6) + self.q01

    def to_json(self) -> dict:
        return {k: np.asarray(getattr(self, k), np.float64).tolist() for k in _KEYS if getattr(self, k) is not None}

    @classmethod
    def from_json(cls, d: dict) -> NormStats:
        return cls(**{k: np.asarray(d[k], np.float32) for k in _KEYS if k in d})


_KEYS = ("mean", "std", "q01", "q99", "min", "max")


def compute_stats(x) -> NormStats:
    """Per-dimension stats over every leading axis of ``x`` [..., D]."""
    x = np.asarray(x, np.float64)
    flat = x.reshape(-1, x.shape[-1])
    if not np.all(np.isfinite(flat)):
        raise ValueError("cannot compute normalisation statistics over NaN or inf values")
    q01, q99 = np.quantile(flat, 0.01, axis=0), np.quantile(flat, 0.99, axis=0)
    return NormStats(
        mean=flat.mean(0).astype(np.float32),
        std=flat.std(0).astype(np.float32),
        q01=q01.astype(np.float32),
        q99=q99.astype(np.float32),
        min=flat.min(0).astype(np.float32),
        max=flat.max(0).astype(np.float32),
    )


def save_stats(path: str, stats: dict[str, NormStats]) -> None:
    atomic_write(path, json.dumps({k: v.to_json() for k, v in stats.items()}, indent=1))


def load_stats(path: str) -> dict[str, NormStats]:
    with open(path) as f:
        return {k: NormStats.from_json(v) for k, v in json.load(f).items()}
