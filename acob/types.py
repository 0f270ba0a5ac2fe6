"""The typed data that crosses module boundaries: observations (as openpi's ``Observation``), the
prefix context z_t, and learner batches (as brax's ``Transition``).

A ``Transition`` batch is what the stream's sampler assembles from R and C and what every
Stage-II update takes; an ``ILBatch`` is a Stage-I batch of demonstration chunks. The field
list is the one definition of what a batch holds: the stream fills it, the learner reads it,
and nothing keeps a parallel list of keys. Both are pytrees (``flax.struct``), so they
device_put, shard (``acob.sharding.batch_sharding``) and jit as they are.

An ``Observation`` is what the model sees at one decision: the instruction tokens, the state and
either privileged features (fast simulation runs) or camera images (pixel runs); the field that
a run does not use is None (acob/vla.py checks which). It is built by ``stream.task_io.TaskIO``
from an env State and stored, in the no_kv_cache mode, as its ``arrays()`` columns.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Bool, Float, Int

__all__ = ["Context", "Observation", "Transition", "ILBatch", "StepBatch", "padded_rows"]


def padded_rows(n: int) -> int:
    """The batch size a varying batch of ``n`` rows is padded to: at least 64, a power of two. Each
    new batch size is a new compiled program, so episodes of any length up to 64 decisions share
    one (acob.policy.encode_padded, acob.critic.correction_flags_of)."""
    return max(64, 1 << max(n - 1, 0).bit_length())


@struct.dataclass
class Context:
    """Prefix KV cache z_t: k, v [L, B, T, kv_heads, head_dim] (after RoPE) and mask [B, T].

    ``state`` q_t [B, S] only for the pi0 variant, whose expert reads the state as a suffix token
    (pi0.5 has it in the prefix, so its cache is the whole context)."""

    k: Float[Array, "L B T Hkv Dh"]
    v: Float[Array, "L B T Hkv Dh"]
    mask: Bool[Array, "B T"]
    state: Float[Array, "B S"] | None = None

    @property
    def positions_used(self):
        return jnp.sum(self.mask, axis=-1)


@struct.dataclass
class Observation:
    """B model observations: ``tokens`` / ``token_mask`` the instruction, ``state`` q_t in [-1, 1],
    then either ``privileged`` features or ``images`` in [-1, 1] with ``image_mask`` (a camera
    slot the robot lacks is False)."""

    tokens: Int[Array, "B Lt"]
    token_mask: Bool[Array, "B Lt"]
    state: Float[Array, "B S"]
    privileged: Float[Array, "B P"] | None = None
    images: Float[Array, "B C H W 3"] | None = None
    image_mask: Bool[Array, "B C"] | None = None

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]

    @property
    def uses_images(self) -> bool:
        return self.images is not None

    def arrays(self) -> dict:
        """The fields that are set, by name (what an episode file stores)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}

    @classmethod
    def from_arrays(cls, arrays: dict) -> Observation:
        """The inverse of ``arrays`` (unknown names are an error, not ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(arrays) - names)
        if unknown:
            raise KeyError(f"not observation fields: {unknown} (fields: {sorted(names)})")
        return cls(**arrays)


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
    intervened: Float[Array, " B"]
    rewards: Float[Array, "B He"]
    done: Float[Array, " B"]
    success: Float[Array, " B"]
    c: Float[Array, " B"]
    rl_mask: Float[Array, " B"]
    ctx: Context | None = None
    ctx_next: Context | None = None
    obs: Observation | None = None
    obs_next: Observation | None = None
    # The Monte Carlo return from o_t of the episode that holds it (stream.buffers.chunk_returns):
    # the calibration floor of a Cal-QL critic (ACoBConfig.cql_alpha > 0).
    mc_return: Float[Array, " B"] | None = None
    # What behaviour cloning imitates (Eq. 13) where it differs from a_exec: a DART
    # demonstration's clean labels beside its noisy executed commands (None: a_exec).
    a_bc: Float[Array, "B H D"] | None = None
    # 1 for the rows sampled from the correction buffer C (Algorithm 1 draws B/2 from each of R and
    # C), 0 for those from R; None: not known (every row counts as R's).
    from_c: Float[Array, " B"] | None = None

    @property
    def size(self) -> int:
        return self.a_exec.shape[0]

    @property
    def bc_target(self):
        return self.a_exec if self.a_bc is None else self.a_bc


@struct.dataclass
class ILBatch:
    """Stage-I imitation: model observations and their demonstrated chunks (model space);
    ``mask`` weights rows (None: all ones)."""

    obs: Observation
    actions: Float[Array, "B H D"]
    mask: Float[Array, " B"] | None = None


@struct.dataclass
class StepBatch:
    """B single-step transitions (o_t, u_t, r_t, o_{t+1}, d_t) for a learner without action chunks
    or contexts (acob.sac, HIL-SERL's): ``action`` in the model's [-1, 1] space; ``mask`` weights rows."""

    obs: Observation
    action: Float[Array, "B A"]
    reward: Float[Array, " B"]
    next_obs: Observation
    done: Float[Array, " B"]
    mask: Float[Array, " B"]
