"""Observation-schema-aware compaction of prefix contexts (Section III-C, formation).

A run's observation schema fixes which prefix positions can ever be valid:
the camera slots the platform has (or the privileged tokens), the instruction
tokens actually used, and the state tokens. Positions outside the schema (an
absent third camera, text padding) are dropped before persistence and
restored, masked out, on read. A context with a valid position outside the
schema raises instead of losing data.

Record layout: ``[2, L, Tc, kv_heads, head_dim]`` (k then v, kept positions only).
"""

from __future__ import annotations

import numpy as np

from acob.config import ModelConfig

__all__ = ["ContextCodec", "schema_mask"]


def schema_mask(
    cfg: ModelConfig, *, use_images: bool, active_cameras=None, text_tokens: int | None = None
) -> np.ndarray:
    """bool[T]: prefix positions this run's observations can make valid."""
    if use_images:
        cams = np.zeros(cfg.num_cameras, bool)
        cams[list(range(cfg.num_cameras)) if active_cameras is None else list(active_cameras)] = True
        obs = np.repeat(cams, cfg.tokens_per_image)
    else:
        obs = np.ones(cfg.num_privileged_tokens, bool)
    n_text = cfg.max_text_tokens if text_tokens is None else int(text_tokens)
    if not 0 < n_text <= cfg.max_text_tokens:
        raise ValueError(f"text_tokens must be in (0, {cfg.max_text_tokens}], got {text_tokens}")
    text = np.arange(cfg.max_text_tokens) < n_text
    return np.concatenate([obs, text, np.ones(cfg.state_dim, bool)])


class ContextCodec:
    def __init__(self, cfg: ModelConfig, schema: np.ndarray, dtype):
        self.cfg = cfg
        self.schema = np.asarray(schema, bool)
        self.keep = np.flatnonzero(self.schema)
        self.full_len = self.schema.size
        self.dtype = np.dtype(dtype)
        self.record_shape = (2, cfg.depth, self.keep.size, cfg.num_kv_heads, cfg.head_dim)

    def encode(self, k, v, mask):
        """k, v [L, N, T, Hkv, Dh], mask [N, T] -> records [N, *record_shape], compact masks [N, Tc]."""
        k, v, mask = np.asarray(k), np.asarray(v), np.asarray(mask, bool)
        if mask.shape[-1] != self.full_len:
            raise ValueError(f"context mask has {mask.shape[-1]} positions, schema has {self.full_len}")
        outside = mask & ~self.schema[None]
        if outside.any():
            pos = np.flatnonzero(outside.any(0))[:8].tolist()
            raise ValueError(f"context has valid positions outside the observation schema: {pos}")
        kv = np.stack([k[:, :, self.keep], v[:, :, self.keep]])  # [2, L, N, Tc, Hkv, Dh]
        return np.ascontiguousarray(kv.transpose(2, 0, 1, 3, 4, 5)).astype(self.dtype), mask[:, self.keep]

    def decode(self, records, compact_mask):
        """-> k, v [L, N, T, Hkv, Dh] and mask [N, T], inactive positions restored as masked zeros."""
        records = np.asarray(records)
        n = records.shape[0]
        shape = (self.cfg.depth, n, self.full_len, self.cfg.num_kv_heads, self.cfg.head_dim)
        k = np.zeros(shape, records.dtype)
        v = np.zeros(shape, records.dtype)
        k[:, :, self.keep] = records[:, 0].transpose(1, 0, 2, 3, 4)
        v[:, :, self.keep] = records[:, 1].transpose(1, 0, 2, 3, 4)
        mask = np.zeros((n, self.full_len), bool)
        mask[:, self.keep] = np.asarray(compact_mask, bool)
        return k, v, mask
