"""Learner updates: jit vs no-jit, frozen subspaces, metrics, and a behavioural training run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acob.config import ACoBConfig
from acob.learner import make_learner
from acob.state import init_acob, merge_vla
from acob.types import ILBatch, Transition
from tests.conftest import fresh_acob_state, make_batch, make_obs


def _tree_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _max_diff(a, b):
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_joint_update_jit_matches_no_jit(tiny_cfg, tiny_models, tiny_vla, tiny_learner):
    """The joint critic-actor update (every loss term) unjitted against jitted with donation."""
    graphs, _ = tiny_models
    batch = make_batch(tiny_cfg, tiny_vla, batch=6, seed=1)
    eager = make_learner(graphs, ACoBConfig(), jit=False)
    rng = jax.random.key(5)
    s_eager, m_eager = eager.joint_update(fresh_acob_state(tiny_models), batch, rng)
    s_jit, m_jit = tiny_learner.joint_update(fresh_acob_state(tiny_models), batch, rng)
    assert _max_diff(s_eager, s_jit) < 1e-5
    for k in m_eager:
        np.testing.assert_allclose(m_eager[k], m_jit[k], rtol=1e-4, atol=1e-5, err_msg=k)


def test_updates_touch_only_their_parameters(tiny_cfg, tiny_models, tiny_vla, tiny_learner):
    batch = make_batch(tiny_cfg, tiny_vla, batch=6, seed=2)
    s0 = fresh_acob_state(tiny_models)
    keep = jax.tree.map(jnp.array, s0)  # s0 is donated below
    s1, m = tiny_learner.cta_cycle(s0, batch, jax.random.key(0))
    assert _tree_equal(s1.expert, keep.expert)  # psi frozen
    assert _tree_equal(s1.lora_ref, keep.lora_ref)  # theta_0 frozen
    assert not _tree_equal(s1.lora, keep.lora)  # theta trains
    assert not _tree_equal(s1.critic, keep.critic)
    assert not _tree_equal(s1.target_critic, keep.target_critic)
    # Polyak: the target moved by about tau of the online step, no more.
    assert _max_diff(s1.target_critic, keep.target_critic) < 0.05 * _max_diff(s1.critic, keep.critic) + 1e-9
    # The actor optimiser holds moments for the LoRA leaves only.
    n_lora = len(jax.tree.leaves(keep.lora))
    assert len(jax.tree.leaves(s1.actor_opt)) == 2 * n_lora + 1  # adam mu, nu + count
    assert int(s1.step) == 1
    expected = {
        "critic_loss",
        "td_loss",
        "rank_loss",
        "actor_loss",
        "bc_loss",
        "rel_loss",
        "ref_loss",
        "critic_grad_norm",
        "actor_grad_norm",
        "correction_fraction",
        "delta_adv_mean",
    }
    assert expected <= set(m)
    assert all(bool(jnp.isfinite(v)) for v in m.values())
    c_expected = float(np.mean(np.asarray(batch.intervened)))
    np.testing.assert_allclose(m["correction_fraction"], c_expected, atol=1e-6)


def test_critic_warmup_leaves_the_policy_alone(tiny_cfg, tiny_models, tiny_vla, tiny_learner):
    batch = make_batch(tiny_cfg, tiny_vla, batch=6, seed=3)
    s0 = fresh_acob_state(tiny_models)
    lora0 = jax.tree.map(jnp.array, s0.lora)
    s1, m = tiny_learner.critic_warmup(s0, batch, jax.random.key(1))
    assert _tree_equal(s1.lora, lora0)
    assert "td_loss" in m and "actor_loss" not in m


def test_stage1_il_step_learns_the_demonstrations(tiny_cfg, tiny_models):
    graphs, il0 = tiny_models
    learner = make_learner(graphs, ACoBConfig(il_lr=3e-3))
    il = jax.tree.map(jnp.array, il0)
    obs = make_obs(tiny_cfg, 16, seed=11)
    target = jnp.tanh(obs.privileged[:, : tiny_cfg.action_dim])[:, None, :].repeat(tiny_cfg.horizon, 1)
    noise = jax.random.normal(jax.random.key(7), target.shape)

    def action_error(il):
        vla = merge_vla(graphs, il.params, il.lora)
        return float(jnp.mean((vla.sample_actions(vla.encode_prefix(obs)[0], noise) - target) ** 2))

    before = action_error(il)
    for i in range(150):
        il, m = learner.il_step(il, ILBatch(obs=obs, actions=target), jax.random.key(i))
    assert action_error(il) < 0.3 * before
    assert not _tree_equal(il.params["prefix"], il0.params["prefix"])  # full-parameter training


def test_bad_batch_is_rejected(tiny_cfg, tiny_vla, tiny_learner, tiny_models):
    batch = make_batch(tiny_cfg, tiny_vla, batch=4, seed=4)
    with pytest.raises(TypeError, match="Transition"):  # an untyped dict of the same arrays
        tiny_learner.critic_update(fresh_acob_state(tiny_models), dict(vars(batch)), jax.random.key(0))
    with pytest.raises(KeyError, match="ctx"):  # no z_t and no prefix weights to compute it
        tiny_learner.actor_update(fresh_acob_state(tiny_models), batch.replace(ctx=None), jax.random.key(0))


# --- behaviour: corrections beat proposals, and the policy moves toward them --------------------


def _synthetic(tiny_cfg, tiny_vla, direction_sign, n=48, seed=0):
    """Failed episodes where an operator always shifts the proposal along +d (or -d)."""
    rng = np.random.default_rng(seed)
    obs = make_obs(tiny_cfg, n, seed=seed + 100)
    ctx, feat = tiny_vla.encode_prefix(obs)
    noise = jax.random.normal(jax.random.key(seed), (n, tiny_cfg.horizon, tiny_cfg.action_dim))
    a_prop = tiny_vla.sample_actions(ctx, noise) + 0.1 * rng.normal(size=noise.shape)
    d = np.zeros(tiny_cfg.action_dim, np.float32)
    d[0] = 1.0
    a_exec = a_prop + direction_sign * 0.5 * d
    return Transition(
        ctx=ctx,
        ctx_next=ctx,
        feat=feat,
        state=obs.state,
        feat_next=feat,
        state_next=obs.state,
        a_exec=jnp.asarray(a_exec, jnp.float32),
        a_prop=jnp.asarray(a_prop, jnp.float32),
        intervened=jnp.ones(n),
        c=jnp.ones(n),  # every shift (0.5) is far above eps_a: all effective corrections
        rewards=jnp.zeros((n, 3)),
        done=jnp.ones(n),
        rl_mask=jnp.ones(n),
        success=jnp.zeros(n),
    ), d


@pytest.fixture(scope="module")
def rl_only_learner(tiny_models):
    # w_BC = w_ref = 0: the policy can only move through the critic's relative advantage.
    acob = ACoBConfig(actor_weights=(0.0, 1.0, 0.0), actor_lr=3e-3, critic_lr=1e-3)
    return acob, make_learner(tiny_models[0], acob)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_policy_moves_the_way_the_corrections_point(tiny_cfg, tiny_models, tiny_vla, rl_only_learner, sign):
    acob, learner = rl_only_learner
    data, d = _synthetic(tiny_cfg, tiny_vla, sign)
    graphs, il = tiny_models
    state = init_acob(graphs, il, acob, jax.random.key(2))
    n, b = data.a_exec.shape[0], 16
    rng = np.random.default_rng(0)

    def take(idx):
        return jax.tree.map(lambda x: x[:, idx] if x.ndim == 5 else x[idx], data)

    for i in range(100):  # critic warm-up: the ranking loss learns A(exec) > A(prop)
        state, m = learner.critic_warmup(state, take(rng.choice(n, b, replace=False)), jax.random.key(i))
    for i in range(200):
        state, m = learner.cta_cycle(state, take(rng.choice(n, b, replace=False)), jax.random.key(1000 + i))
    # The critic ranks every correction above its proposal by the margin.
    assert float(m["rank_loss"]) < 1e-2
    assert float(m["adv_gap_corrections"]) > 0.5 * acob.rank_margin
    # The policy moved along the correction direction, and more than across it.
    noise = jax.random.normal(jax.random.key(99), data.a_exec.shape)
    a_theta = learner.sample(state.lora, state.expert, data.ctx, noise)
    a_ref = learner.sample(state.lora_ref, state.expert, data.ctx, noise)
    shift = np.asarray(jnp.mean(a_theta - a_ref, axis=(0, 1)))
    along = float(shift @ d) * sign
    across = float(np.linalg.norm(shift - (shift @ d) * d))
    assert along > 0.05, (shift, sign)
    assert along > across, (shift, sign)
    assert float(m["delta_adv_positive"]) > 0.5


def test_no_kv_cache_mode_matches_cached_contexts(tiny_cfg, tiny_models, tiny_vla, tiny_learner):
    """M1 recomputes z from stored observations; the update must equal the one from stored contexts."""
    graphs, il = tiny_models
    batch = make_batch(tiny_cfg, tiny_vla, batch=6, seed=8)
    obs, obs_next = make_obs(tiny_cfg, 6, 8), make_obs(tiny_cfg, 6, 1008)  # what make_batch encoded
    cached = tiny_learner.critic_update(
        init_acob(graphs, il, ACoBConfig(), jax.random.key(3)), batch, jax.random.key(4)
    )
    raw = batch.replace(ctx=None, ctx_next=None, obs=obs, obs_next=obs_next)
    state = init_acob(graphs, il, ACoBConfig(), jax.random.key(3), keep_prefix=True)
    recomputed = tiny_learner.critic_update(state, raw, jax.random.key(4))
    assert _max_diff(cached[0].critic, recomputed[0].critic) < 1e-5
    np.testing.assert_allclose(cached[1]["td_loss"], recomputed[1]["td_loss"], rtol=1e-5)
    with pytest.raises(KeyError, match="ctx_next"):
        tiny_learner.critic_update(init_acob(graphs, il, ACoBConfig(), jax.random.key(3)), raw, jax.random.key(4))


def test_bc_reads_the_replay_half_and_leaves_the_correction_half_to_the_critic(tiny_cfg, tiny_models, tiny_vla):
    """bc_rows="replay" (the default): BC's loss and gradient are those of the rows drawn from R;
    whatever the rows drawn from C ask BC to imitate changes nothing. bc_rows="batch" imitates both."""
    graphs, _ = tiny_models
    batch = make_batch(tiny_cfg, tiny_vla, batch=8, seed=4)
    batch = batch.replace(success=jnp.ones((8,), jnp.float32))
    from_c = jnp.asarray((np.arange(8) >= 4).astype(np.float32))
    wild = batch.a_exec.at[4:].set(0.9)  # C-half labels far from anything in R
    one = make_learner(graphs, ACoBConfig(actor_weights=(1.0, 0.0, 0.0)), jit=False)
    both = make_learner(graphs, ACoBConfig(actor_weights=(1.0, 0.0, 0.0), bc_rows="batch"), jit=False)
    rng = jax.random.key(3)
    _, m_a = one.actor_update(fresh_acob_state(tiny_models), batch.replace(from_c=from_c), rng)
    s_b, m_b = one.actor_update(fresh_acob_state(tiny_models), batch.replace(from_c=from_c, a_bc=wild), rng)
    np.testing.assert_allclose(m_a["bc_loss"], m_b["bc_loss"], rtol=1e-6)
    assert float(m_b["behavior_fraction"]) == pytest.approx(0.5)
    _, m_c = both.actor_update(fresh_acob_state(tiny_models), batch.replace(from_c=from_c, a_bc=wild), rng)
    assert abs(float(m_c["bc_loss"]) - float(m_a["bc_loss"])) > 0.1  # the C half counts here
    # without provenance (synthetic batches, older callers) every row counts as R's
    _, m_d = one.actor_update(fresh_acob_state(tiny_models), batch.replace(a_bc=wild), rng)
    np.testing.assert_allclose(m_d["bc_loss"], m_c["bc_loss"], rtol=1e-6)
