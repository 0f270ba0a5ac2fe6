"""The pi0 variant of the VLA (ModelConfig.variant="pi0", the pi0_bc baseline): the state as a
continuous suffix token, flow time fused into the action tokens, plain RMSNorm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from acob import policy
from acob.config import ACoBConfig, get_preset
from acob.learner import make_learner
from acob.lora import split_trainable
from acob.state import init_acob, init_il, merge_vla
from acob.types import ILBatch
from acob.vla import joint_velocity, sample_actions, sample_actions_pair
from tests.conftest import make_obs

CFG = get_preset("tiny", variant="pi0")


@pytest.fixture(scope="module")
def models():
    graphs, il = init_il(CFG, ACoBConfig(), jax.random.key(0))
    # Non-zero LoRA B and final norm, so every path through the expert carries signal.
    il = il.replace(lora=jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.key(3), x.shape), il.lora))
    return graphs, il


@pytest.fixture(scope="module")
def vla(models):
    graphs, il = models
    return merge_vla(graphs, il.params, il.lora)


def test_parameters_are_pi0s_not_pi05s(vla):
    names = {".".join(map(str, k)) for k, _ in nnx.to_flat_state(nnx.state(vla))}
    assert {"expert.state_proj", "expert.action_time_mlp_in", "expert.action_time_mlp_out"} <= names
    assert not any(
        n.startswith(("prefix.state_embed", "expert.time_mlp", "expert.final_mod", "expert.blocks.mod_")) for n in names
    ), names
    assert CFG.prefix_len(False) == get_preset("tiny").prefix_len(False) - CFG.state_dim


@pytest.mark.parametrize("images", [False, True])
def test_cached_prefix_matches_uncached_joint_forward(vla, images):
    obs = make_obs(CFG, 4, seed=3, images=images)
    x = jax.random.normal(jax.random.key(0), (4, CFG.horizon, CFG.action_dim))
    eta = jnp.array([0.9, 0.5, 0.1, 0.01])
    cached = vla.expert(vla.encode_prefix(obs)[0], x, eta)
    joint = joint_velocity(vla.prefix, vla.expert, obs, x, eta)
    assert float(jnp.max(jnp.abs(cached))) > 1e-2
    np.testing.assert_allclose(cached, joint, atol=2e-5, rtol=1e-5)


def test_the_state_enters_through_the_suffix_only(vla):
    obs = make_obs(CFG, 3, seed=5)
    moved = obs.replace(state=-obs.state)
    ctx, ctx_moved = vla.encode_prefix(obs)[0], vla.encode_prefix(moved)[0]
    np.testing.assert_array_equal(ctx.k, ctx_moved.k)  # the prefix cache does not see the state
    noise = jax.random.normal(jax.random.key(1), (3, CFG.horizon, CFG.action_dim))
    a, b = sample_actions(vla.expert, ctx, noise, 4), sample_actions(vla.expert, ctx_moved, noise, 4)
    assert float(jnp.max(jnp.abs(a - b))) > 1e-3  # the expert does
    with pytest.raises(ValueError, match="needs the state"):
        vla.expert(ctx.replace(state=None), noise, jnp.full((3,), 0.5))


def test_policy_path_and_paired_decode_agree_with_single_decodes(models, vla):
    graphs, il = models
    obs = make_obs(CFG, 3, seed=4)
    rng = jax.random.key(2)
    out = policy.jit_policy(graphs)[2](il.params, il.lora["expert"], obs, rng)
    x, n = policy.noise(graphs, rng, 3), CFG.num_sample_steps
    for i in range(n):
        x = x - joint_velocity(vla.prefix, vla.expert, obs, x, jnp.full((3,), 1.0 - i / n)) / n
    np.testing.assert_allclose(out.actions, x, atol=5e-5, rtol=1e-5)
    # Two chunks in one decode (one state token per block) equal their own decodes.
    _, lora, _ = split_trainable(vla.expert)
    other = jax.tree.map(lambda v: 2.0 * v, vla.expert.blocks.stacked())
    other = {k: v for k, v in other.items() if "_lora_" in k}
    eps = policy.noise(graphs, rng, 3)
    a, b = sample_actions_pair(vla.expert, other, out.ctx, eps, n)
    np.testing.assert_allclose(a, sample_actions(vla.expert, out.ctx, eps, n), atol=2e-5)
    assert float(jnp.max(jnp.abs(a - b))) > 1e-4


def test_stage1_fits_a_batch_and_stage2_says_it_takes_pi05(models):
    graphs, il = init_il(CFG, ACoBConfig(il_lr=3e-3, il_warmup_steps=1), jax.random.key(1))
    learner = make_learner(graphs, ACoBConfig(il_lr=3e-3, il_warmup_steps=1))
    obs = make_obs(CFG, 8, seed=7)
    acts = jnp.tanh(obs.state[:, None, : CFG.action_dim].repeat(CFG.horizon, 1))  # the state decides the chunk
    batch = ILBatch(obs=obs, actions=acts)
    first = None
    for i in range(60):
        il, m = learner.il_step(il, batch, jax.random.key(i % 4))
        first = first if first is not None else float(m["il_loss"])
    assert float(m["il_loss"]) < 0.5 * first, (first, float(m["il_loss"]))
    with pytest.raises(ValueError, match="Stage I only"):
        init_acob(graphs, il, ACoBConfig(), jax.random.key(0))
