"""The typed data that crosses module boundaries: learner batches (as brax's ``Transition``).

A ``Transition`` batch is what the stream's sampler assembles from R and C and what every
Stage-II update takes; an ``ILBatch`` is a Stage-I batch of demonstration chunks. The field
list is the one definition of what a batch holds: the stream fills it, the learner reads it,
and nothing keeps a parallel list of keys. Both are pytrees (``flax.struct``), so they
device_put, shard (``acob.sharding.batch_sharding``) and jit as they are.

Model observations stay dicts of arrays (``tokens``, ``token_mask``, ``state`` and either
``privileged`` or ``images`` + ``image_mask``; acob/vla.py checks them) because their keys
differ between privileged and image runs.
"""

from __future__ import annotations

from flax import struct
from jaxtyping import Array, Float

from acob.vla import Context

__all__ = ["Transition", "ILBatch"]


@struct.dataclass
class Transition:
    """B transitions (o_t, a_prop, a_exec, i_t, r, o_{t+1}) with their frozen inputs.

    ``feat``/``state`` are the critics' inputs at o_t (``_next``: at o_{t+1}); ``a_exec`` is the
    executed chunk (the operator's where it intervened), ``a_prop`` the policy's proposal, both
    in model space. ``rewards`` holds the executed control periods' rewards; ``c`` is the
    effective-correction flag c_t (Section III-B), computed once when the episode is committed.
    ``rl_mask`` weights each row in the RL terms (1 for sampled transitions). The contexts
    z_t / z_{t+1} come from the store; without them (the no_kv_cache mode) ``obs``/``obs_next``
    carry raw observations and the learner encodes them with its prefix weights.
    """

    feat: Float[Array, "B F"]
    state: Float[Array, "B S"]
    feat_next: Float[Array, "B F"]
    state_next: Float[Array, "B S"]
    a_exec: Float[Array, "B H D"]
    a_prop: Float[Array, "B H D"]
    intervened: Float[Array, "B"]
    rewards: Float[Array, "B He"]
    done: Float[Array, "B"]
    success: Float[Array, "B"]
    c: Float[Array, "B"]
    rl_mask: Float[Array, "B"]
    ctx: Context | None = None
    ctx_next: Context | None = None
    obs: dict | None = None
    obs_next: dict | None = None

    @property
    def size(self) -> int:
        return self.a_exec.shape[0]


@struct.dataclass
class ILBatch:
    """Stage-I imitation: model observations and their demonstrated chunks (model space);
    ``mask`` weights rows (None: all ones)."""

    obs: dict
    actions: Float[Array, "B H D"]
    mask: Float[Array, "B"] | None = None
