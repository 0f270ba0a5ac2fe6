"""The trainable subspace: LoRA factors of the action expert, and plain-pytree conversion.

In Stage II only ``nnx.LoRAParam`` leaves train; the optimiser is built over
them alone and policy publication (stream/) moves them alone, as plain nested
dicts of arrays (``to_pure``), never NNX objects.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

__all__ = ["TRAINABLE", "split_trainable", "to_pure", "from_pure", "zero_lora_b", "lora_is_zero", "num_params"]

TRAINABLE = nnx.LoRAParam  # the filter for the Stage-II trainable subspace


def split_trainable(module: nnx.Module):
    """-> (graphdef, lora_state, frozen_state): LoRA first, every other Param second."""
    graphdef, lora, frozen = nnx.split(module, TRAINABLE, nnx.Param)
    return graphdef, lora, frozen


def to_pure(state: nnx.State) -> dict:
    """nnx.State -> nested dict of arrays (what crosses process boundaries)."""
    return state.to_pure_dict()


def from_pure(like: nnx.State, pure: dict) -> nnx.State:
    """Inverse of ``to_pure`` given a state of the same structure (e.g. the current one)."""
    got = jax.tree.structure(pure)
    want = jax.tree.structure(like.to_pure_dict())
    if got != want:
        raise ValueError(f"parameter tree does not match the model: got {got}, expected {want}")
    new = jax.tree.map(lambda x: x, like)
    new.replace_by_pure_dict(pure)
    return new


def zero_lora_b(lora: nnx.State) -> nnx.State:
    """Zero every LoRA B factor, so the LoRA delta is exactly 0 (Stage-II initialisation)."""

    def f(path, x):
        return jnp.zeros_like(x) if "_lora_b" in jax.tree_util.keystr(path) else x

    return jax.tree_util.tree_map_with_path(f, lora)


def lora_is_zero(lora) -> bool:
    """Whether every LoRA B factor is exactly 0, so the LoRA adds exactly nothing to any layer
    (acob.layers.dense adds x @ A @ B): whatever its A factors, the policy is its base's."""
    leaves = [x for path, x in jax.tree_util.tree_leaves_with_path(lora) if "_lora_b" in jax.tree_util.keystr(path)]
    return bool(leaves) and all(not np.any(np.asarray(x)) for x in leaves)


def num_params(tree) -> int:
    return int(sum(int(x.size) for x in jax.tree.leaves(tree)))
