"""How a decode is built (issue 15's switches) never changes what it computes.

Fused q/k/v and gate/up projections, jax.nn.dot_product_attention, scan unrolling, the paired
theta/reference decode and the shared bootstrap decode are each checked against the plain build,
with LoRA factors that are not zero (a zero B would hide a LoRA applied to the wrong rows).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acob import policy
from acob.config import ACoBConfig
from acob.learner import make_learner
from acob.lora import from_pure, to_pure
from acob.state import init_il
from tests.conftest import fresh_acob_state, make_batch, make_obs


def _random_lora(lora, seed):
    """The LoRA with every factor random (B too), so each LoRA changes the expert's output."""
    pure = to_pure(lora)
    leaves, tree = jax.tree.flatten(pure)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    leaves = [0.3 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)]
    return from_pure(lora, jax.tree.unflatten(tree, leaves))


@pytest.mark.parametrize(
    "variant",
    [dict(fuse_projections=False), dict(attention_impl="xla"), dict(decode_unroll=2, layer_unroll=3)],
    ids=["unfused", "xla_attention", "unrolled"],
)
def test_decode_builds_compute_the_same_function(tiny_cfg, tiny_models, variant):
    graphs, il = tiny_models
    other, _ = init_il(tiny_cfg.replace(**variant), ACoBConfig(), jax.random.key(0))
    lora = _random_lora(il.lora["expert"], 3)
    obs = make_obs(tiny_cfg, 3, seed=11, images=True)
    eps = policy.noise(graphs, jax.random.key(2), 3)
    out = []
    for g in (graphs, other):
        ctx, _ = policy.encode(g, il.params["prefix"], obs)
        out.append((ctx.k, policy.sample(g, il.params["expert"], lora, ctx, eps)))
    (k0, a0), (k1, a1) = out
    assert float(jnp.std(a0)) > 0.1
    np.testing.assert_allclose(k1, k0, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(a1, a0, atol=5e-5, rtol=1e-5)


def test_paired_decode_is_two_decodes_with_the_same_gradient(tiny_cfg, tiny_models):
    graphs, il = tiny_models
    expert = il.params["expert"]
    theta, ref = _random_lora(il.lora["expert"], 4), _random_lora(il.lora["expert"], 5)
    obs = make_obs(tiny_cfg, 4, seed=12)
    ctx, _ = policy.encode(graphs, il.params["prefix"], obs)
    eps = policy.noise(graphs, jax.random.key(3), 4)
    a_theta, a_ref = policy.sample_pair(graphs, expert, theta, ref, ctx, eps)
    want_theta, want_ref = (policy.sample(graphs, expert, lo, ctx, eps) for lo in (theta, ref))
    assert float(jnp.max(jnp.abs(want_theta - want_ref))) > 0.1  # the two LoRAs really differ
    np.testing.assert_allclose(a_theta, want_theta, atol=5e-5, rtol=1e-5)
    np.testing.assert_allclose(a_ref, want_ref, atol=5e-5, rtol=1e-5)
    w = jax.random.normal(jax.random.key(6), eps.shape)
    g_pair = jax.grad(lambda lo: jnp.sum(w * policy.sample_pair(graphs, expert, lo, ref, ctx, eps)[0]))(theta)
    g_one = jax.grad(lambda lo: jnp.sum(w * policy.sample(graphs, expert, lo, ctx, eps)))(theta)
    for x, y in zip(jax.tree.leaves(g_pair), jax.tree.leaves(g_one)):
        np.testing.assert_allclose(x, y, atol=1e-4, rtol=1e-4)


def _loops(fn, *args) -> int:
    """Loops in the lowered program: one decode is an Euler-step loop around a layer loop."""
    return jax.jit(fn).lower(*args).as_text().count("stablehlo.while")


def test_the_cycle_decodes_once_per_distinct_decode(tiny_cfg, tiny_models, tiny_vla):
    graphs, _ = tiny_models
    batch = make_batch(tiny_cfg, tiny_vla, batch=4, seed=2)
    state, rng = fresh_acob_state(tiny_models), jax.random.key(0)
    counts = {}
    for name, acob in {
        "plain": ACoBConfig(share_bootstrap_decode=False),
        "shared": ACoBConfig(share_bootstrap_decode=True),
        "paired": ACoBConfig(share_bootstrap_decode=True, pair_reference_decode=True),
    }.items():
        counts[name] = _loops(make_learner(graphs, acob, jit=False).cta_cycle, state, batch, rng)
    # N_c = 2 bootstrap decodes become one; the reference decode joins theta's.
    assert counts["plain"] - counts["shared"] == 2, counts
    assert counts["shared"] - counts["paired"] == 2, counts


def test_paired_reference_decode_gives_the_same_actor_update(tiny_cfg, tiny_models, tiny_vla):
    graphs, _ = tiny_models
    batch = make_batch(tiny_cfg, tiny_vla, batch=6, seed=3)
    rng = jax.random.key(7)
    out = []
    for pair in (False, True):
        acob = ACoBConfig(pair_reference_decode=pair)
        state = fresh_acob_state(tiny_models, acob)
        # A reference that differs from theta, so a swapped or dropped LoRA would show.
        state = state.replace(lora_ref=_random_lora(state.lora_ref, 8), lora=_random_lora(state.lora, 9))
        out.append(make_learner(graphs, acob).actor_update(state, batch, rng))
    (s0, m0), (s1, m1) = out
    assert float(m0["ref_loss"]) > 1e-3
    for k in ("actor_loss", "rel_loss", "ref_loss", "bc_loss", "actor_grad_norm"):
        np.testing.assert_allclose(m1[k], m0[k], rtol=1e-4, atol=1e-5, err_msg=k)
    for x, y in zip(jax.tree.leaves(s1.lora), jax.tree.leaves(s0.lora)):
        np.testing.assert_allclose(x, y, atol=1e-6)
