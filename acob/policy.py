"""The one policy path: encode the prefix once, then sample a chunk with a given LoRA and noise.

    z_t, feat = encode(graphs, prefix, obs)                   F(o_t, l, q_t), once per decision
    a         = sample(graphs, expert, lora, z_t, noise)      Euler(G_{psi, theta}, z_t, eps)
    a         = act(graphs, params, lora, obs, rng).actions   both, noise drawn from rng

Every caller goes through these functions: the actor (``stream.actor_loop.ActorCore``), the
learner (TD bootstrap, the actor update, ``Learner.sample``), Stage-I fits and evaluation, videos
and the benchmarks, as brax's ``make_inference_fn`` is the one inference path of its agents. The
split matters: the actor keeps ``z_t`` (the learner trains from it, never re-encoding), and the
learner decodes stored contexts with several LoRAs and one noise (theta and the frozen reference
of Eq. 11).
"""

from __future__ import annotations

import functools

import jax
import numpy as np
from flax import nnx, struct
from jaxtyping import Array, Float

from acob.state import Graphs, merge_expert, merge_prefix
from acob.types import Context, Observation, padded_rows
from acob.vla import sample_actions, sample_actions_pair

__all__ = ["PolicyOutput", "encode", "encode_padded", "sample", "sample_pair", "noise", "act", "jit_policy"]


@struct.dataclass
class PolicyOutput:
    """One decision: the context z_t, the frozen features for the critics, the chunk (model space)."""

    ctx: Context
    feat: Float[Array, "B F"]
    actions: Float[Array, "B H D"]


def encode(graphs: Graphs, prefix: nnx.State, obs: Observation) -> tuple[Context, jax.Array]:
    """-> (z_t, feat): the prefix KV cache and the frozen features omega is built from."""
    return merge_prefix(graphs, prefix).encode(obs)


def encode_padded(encode_fn, prefix: nnx.State, obs: Observation) -> tuple[Context, np.ndarray]:
    """``encode_fn(prefix, obs)`` (a jitted ``encode``) with the batch padded to at least 64 rows and
    a power of two by repeating its last row; returns the context and features of the batch's rows, on the
    host (numpy).

    For batches whose size varies from call to call (a demonstration episode's decisions): each
    size is a new program, and at the ``small`` preset on a GPU one costs 3-5 s to compile, so
    80 demonstrations of 23 lengths spent two minutes compiling. Padding and cutting happen on
    the host, which compiles nothing. Rows are encoded independently, so padding changes no row."""
    b = obs.batch_size
    size = padded_rows(b)
    pad = jax.tree.map(lambda x: np.concatenate([x, np.repeat(np.asarray(x)[-1:], size - b, axis=0)]), obs)
    ctx, feat = jax.device_get(encode_fn(prefix, pad))
    cut = Context(k=ctx.k[:, :b], v=ctx.v[:, :b], mask=ctx.mask[:b], state=None if ctx.state is None else ctx.state[:b])
    return cut, feat[:b]


def sample(
    graphs: Graphs, expert: nnx.State, lora: nnx.State, ctx: Context, eps: Float[Array, "B H D"]
) -> Float[Array, "B H D"]:
    """A chunk from z_t with the expert base ``expert`` and LoRA ``lora``, from noise ``eps``
    (differentiable in ``lora``: the relative-advantage loss backpropagates through it)."""
    return sample_actions(merge_expert(graphs, expert, lora), ctx, eps, graphs.model.num_sample_steps)


def sample_pair(
    graphs: Graphs, expert: nnx.State, lora: nnx.State, other: nnx.State, ctx: Context, eps: Float[Array, "B H D"]
) -> tuple[Float[Array, "B H D"], Float[Array, "B H D"]]:
    """(sample(.., lora, ..), sample(.., other, ..)) from the same noise, as one decode (Eq. 11's
    theta and reference chunks: the expert's weights and z_t are read once for both)."""
    other_lora = merge_expert(graphs, expert, other).blocks.stacked()
    return sample_actions_pair(merge_expert(graphs, expert, lora), other_lora, ctx, eps, graphs.model.num_sample_steps)


def noise(graphs: Graphs, rng: jax.Array, batch: int) -> Float[Array, "B H D"]:
    """eps ~ N(0, I) of a chunk, the shape every decode starts from."""
    cfg = graphs.model
    return jax.random.normal(rng, (batch, cfg.horizon, cfg.action_dim))


def act(graphs: Graphs, params: dict, lora: nnx.State, obs: Observation, rng: jax.Array) -> PolicyOutput:
    """Encode once and sample: ``params`` holds ``prefix`` and ``expert`` (the Stage-I tree)."""
    ctx, feat = encode(graphs, params["prefix"], obs)
    eps = noise(graphs, rng, obs.batch_size)
    return PolicyOutput(ctx=ctx, feat=feat, actions=sample(graphs, params["expert"], lora, ctx, eps))


@functools.lru_cache(maxsize=8)
def jit_policy(graphs: Graphs):
    """Jitted (encode, sample, act) for one model: compiled once per input shape and process,
    shared by every caller with an equal ``graphs`` (static; graphs compare by structure, so a
    run loaded twice shares them), which passes parameters and LoRAs as arguments."""
    return (
        jax.jit(lambda prefix, obs: encode(graphs, prefix, obs)),
        jax.jit(lambda expert, lora, ctx, eps: sample(graphs, expert, lora, ctx, eps)),
        jax.jit(lambda params, lora, obs, rng: act(graphs, params, lora, obs, rng)),
    )
