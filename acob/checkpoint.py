"""Restoring orbax checkpoints into a model's structure, with one clear error when they do not fit.

A checkpoint made with another preset or model config differs in shapes or in its tree; orbax
then raises deep inside its restore machinery. ``restore`` turns that into one ValueError that
names the checkpoint directory and step and says what to do.
"""

from __future__ import annotations

import jax
import orbax.checkpoint as ocp

__all__ = ["restore"]


def restore(mgr, step, like, where: str):
    """``like``'s structure filled from checkpoint ``step`` of ``mgr`` (a CheckpointManager, or a
    StandardCheckpointer with ``step`` a directory path)."""
    target = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    try:
        if isinstance(mgr, ocp.CheckpointManager):
            return mgr.restore(step, args=ocp.args.StandardRestore(target))
        return mgr.restore(step, target)
    except ValueError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"{where}: the checkpoint{'' if isinstance(step, str) else f' at step {step}'} does not "
            f"fit this model ({first}); it was made with another preset or config: use a new run "
            f"directory, or the flags it was made with"
        ) from None
