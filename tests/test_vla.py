"""The VLA: cached vs uncached prefix, LoRA zero init, masks, sampler gradients, tokenizer, sizes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from acob import policy
from acob.config import ModelConfig, get_preset
from acob.inspect import param_counts
from acob.lora import from_pure, split_trainable, to_pure, zero_lora_b
from acob.tokenizer import ByteTokenizer
from acob.types import Observation
from acob.vla import ActionExpert, joint_velocity, sample_actions
from tests.conftest import make_obs


@pytest.mark.parametrize("images", [False, True])
def test_cached_prefix_matches_uncached_joint_forward(tiny_cfg, tiny_vla, images):
    obs = make_obs(tiny_cfg, 4, seed=3, images=images)
    x = jax.random.normal(jax.random.key(0), (4, tiny_cfg.horizon, tiny_cfg.action_dim))
    eta = jnp.array([0.9, 0.5, 0.1, 0.01])
    ctx, _ = tiny_vla.encode_prefix(obs)
    cached = tiny_vla.expert(ctx, x, eta)
    joint = joint_velocity(tiny_vla.prefix, tiny_vla.expert, obs, x, eta)
    assert float(jnp.max(jnp.abs(cached))) > 1e-2  # a meaningful comparison, not two zeros
    np.testing.assert_allclose(cached, joint, atol=2e-5, rtol=1e-5)


def test_the_policy_path_equals_uncached_euler_jit_or_not(tiny_cfg, tiny_models, tiny_vla):
    """acob.policy (the one encode-then-sample path of actor, learner and evaluation), jitted and
    not, against plain Python Euler steps that recompute the prefix jointly at every step."""
    graphs, il = tiny_models
    obs = make_obs(tiny_cfg, 3, seed=4)
    rng = jax.random.key(1)
    lora = il.lora["expert"]
    out = policy.act(graphs, il.params, lora, obs, rng)
    jitted = policy.jit_policy(graphs)[2](il.params, lora, obs, rng)
    x, n = policy.noise(graphs, rng, 3), tiny_cfg.num_sample_steps
    for i in range(n):
        x = x - joint_velocity(tiny_vla.prefix, tiny_vla.expert, obs, x, jnp.full((3,), 1.0 - i / n)) / n
    assert float(jnp.max(jnp.abs(x))) > 1e-2
    np.testing.assert_allclose(out.actions, x, atol=5e-5, rtol=1e-5)
    np.testing.assert_allclose(jitted.actions, out.actions, atol=1e-5, rtol=1e-5)
    # The context it returns is the one a stored-context decode starts from.
    again = policy.sample(graphs, il.params["expert"], lora, out.ctx, policy.noise(graphs, rng, 3))
    np.testing.assert_allclose(again, out.actions, atol=1e-6)


def test_masked_inputs_do_not_leak(tiny_cfg, tiny_vla):
    obs = make_obs(tiny_cfg, 2, seed=5, images=True)
    obs = obs.replace(image_mask=jnp.array([[True, False], [True, False]]))
    noise = jax.random.normal(jax.random.key(2), (2, tiny_cfg.horizon, tiny_cfg.action_dim))
    base = tiny_vla.sample_actions(tiny_vla.encode_prefix(obs)[0], noise)
    changed = obs.replace(
        images=obs.images.at[:, 1].set(7.0),  # only the absent camera changes
        tokens=jnp.where(obs.token_mask, obs.tokens, 99),
    )  # and the padding
    np.testing.assert_allclose(tiny_vla.sample_actions(tiny_vla.encode_prefix(changed)[0], noise), base, atol=1e-6)
    visible = obs.replace(images=obs.images.at[:, 0].set(7.0))
    assert float(jnp.max(jnp.abs(tiny_vla.sample_actions(tiny_vla.encode_prefix(visible)[0], noise) - base))) > 1e-4


def test_zero_lora_reproduces_the_stage1_expert_exactly(tiny_cfg, tiny_vla):
    obs = make_obs(tiny_cfg, 3, seed=6)
    ctx, _ = tiny_vla.encode_prefix(obs)
    x = jax.random.normal(jax.random.key(3), (3, tiny_cfg.horizon, tiny_cfg.action_dim))
    _, lora, base = split_trainable(tiny_vla.expert)
    plain = ActionExpert(tiny_cfg, rngs=nnx.Rngs(9), lora=False)  # no LoRA factors at all
    nnx.update(plain, base)
    v_plain = plain(ctx, x, 0.4)
    np.testing.assert_array_equal(tiny_vla.expert(ctx, x, 0.4), v_plain)
    # A non-zero B changes the output, so the equality above is not vacuous.
    bumped = jax.tree.map(lambda a: a + 0.05, lora)
    g = nnx.graphdef(tiny_vla.expert)
    assert float(jnp.max(jnp.abs(nnx.merge(g, bumped, base)(ctx, x, 0.4) - v_plain))) > 1e-4
    # zero_lora_b keeps A and zeroes every B.
    z = zero_lora_b(bumped)
    for path, leaf in jax.tree_util.tree_leaves_with_path(to_pure(z)):
        name = jax.tree_util.keystr(path)
        assert bool(jnp.all(leaf == 0)) == ("lora_b" in name), name


def test_trainable_subspace_is_only_lora(tiny_vla):
    _, lora, base = split_trainable(tiny_vla.expert)
    names = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(to_pure(lora))]
    assert names and all("_lora_" in n for n in names)
    assert not any("_lora_" in jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(to_pure(base)))
    assert {n.split("'")[-2].rsplit("_lora_", 1)[0] for n in names} == {"q", "k", "v", "o", "gate", "up", "down"}
    # Plain-dict round trip (what policy publication moves) and a structural mismatch error.
    back = from_pure(lora, to_pure(lora))
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), back, lora))
    with pytest.raises(ValueError, match="does not match"):
        from_pure(lora, {"nope": jnp.zeros(3)})


def test_gradient_flows_through_the_sampler(tiny_cfg, tiny_vla):
    obs = make_obs(tiny_cfg, 2, seed=7)
    ctx, _ = tiny_vla.encode_prefix(obs)
    noise = jax.random.normal(jax.random.key(4), (2, tiny_cfg.horizon, tiny_cfg.action_dim))
    g, lora, base = split_trainable(tiny_vla.expert)

    def f(lora):
        return jnp.sum(sample_actions(nnx.merge(g, lora, base), ctx, noise, tiny_cfg.num_sample_steps) ** 2)

    grads = to_pure(jax.grad(f)(lora))
    b_norm = sum(
        float(jnp.sum(v**2))
        for p, v in jax.tree_util.tree_leaves_with_path(grads)
        if "lora_b" in jax.tree_util.keystr(p)
    )
    assert b_norm > 1e-8  # zero B still receives gradient, so Stage II can leave theta_0


def test_bad_observations_raise(tiny_cfg, tiny_vla):
    obs = make_obs(tiny_cfg, 2)
    with pytest.raises(TypeError, match="Observation, got dict"):
        tiny_vla.encode_prefix(obs.arrays())
    with pytest.raises(KeyError, match="not observation fields"):
        Observation.from_arrays({**obs.arrays(), "pixels": obs.state})
    with pytest.raises(ValueError, match="privileged"):
        tiny_vla.encode_prefix(obs.replace(privileged=jnp.zeros((2, 3))))
    with pytest.raises(ValueError, match="exactly one"):
        tiny_vla.encode_prefix(obs.replace(images=jnp.zeros((2, 2, 16, 16, 3))))
    with pytest.raises(ValueError, match="exactly one"):
        tiny_vla.encode_prefix(obs.replace(privileged=None))
    with pytest.raises(ValueError, match="x_eta"):
        tiny_vla.expert(tiny_vla.encode_prefix(obs)[0], jnp.zeros((2, 3, 3)), 0.5)
    with pytest.raises(ValueError, match="num_kv_heads"):
        ModelConfig(num_heads=3, num_kv_heads=2)


def test_tokenizer_round_trip_and_limits():
    tok = ByteTokenizer(32)
    ids, mask = tok.encode("insert the rubber stopper")
    assert ids.shape == (32,) and mask.sum() == len("insert the rubber stopper") + 2
    assert tok.decode(ids) == "insert the rubber stopper"
    a, _ = tok.encode("transfer the vial")
    assert not np.array_equal(a, ids)
    with pytest.raises(ValueError, match="exceeds max_len"):
        tok.encode("x" * 40)


def test_pi05_shapes_are_pi05_sized():
    counts = param_counts(get_preset("pi05"))
    assert 3.8e8 < counts["vision"] < 4.4e8  # SigLIP So400m/14
    assert 1.9e9 < counts["prefix_llm"] < 2.1e9  # Gemma-2B blocks
    # Gemma-300M blocks (~311M) plus pi0.5's adaRMSNorm time modulation (~113M).
    assert 4.0e8 < counts["action_expert"] < 4.5e8
    assert 0 < counts["lora"] < 0.05 * counts["action_expert"]
    small = param_counts(get_preset("small"))
    assert small["prefix_llm"] > 4 * small["action_expert"]
