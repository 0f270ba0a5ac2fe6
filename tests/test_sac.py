"""hil_serl's SAC agent (acob.sac): it learns, tunes its temperature the right way, and jit agrees."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acob.sac import SACConfig, init_sac, make_sac_learner
from acob.types import Observation, StepBatch

A, S, P = 3, 4, 5
CFG = SACConfig(hidden=64, batch=64, lr=1e-3)  # HIL-SERL's 3e-4 needs more cycles than a test should


def _obs(rng, b, images=False):
    kw = dict(
        tokens=np.zeros((b, 2), np.int32),
        token_mask=np.ones((b, 2), bool),
        state=rng.uniform(-1, 1, (b, S)).astype(np.float32),
    )
    if images:
        kw.update(images=rng.uniform(-1, 1, (b, 2, 16, 16, 3)).astype(np.float32), image_mask=np.ones((b, 2), bool))
    else:
        kw["privileged"] = rng.uniform(-1, 1, (b, P)).astype(np.float32)
    return Observation(**jax.tree.map(jnp.asarray, kw))


def _target(obs):  # the best action of each observation, inside (-1, 1)
    return 0.6 * jnp.tanh(obs.state[:, :A] + obs.privileged[:, :A])


def _bandit_batch(rng, b):
    """One-step episodes (done = 1): reward = -||a - a*(o)||^2 for a uniform random action."""
    obs = _obs(rng, b)
    a = jnp.asarray(rng.uniform(-1, 1, (b, A)).astype(np.float32))
    r = -jnp.sum((a - _target(obs)) ** 2, axis=-1)
    return StepBatch(obs=obs, action=a, reward=r, next_obs=obs, done=jnp.ones((b,)), mask=jnp.ones((b,)))


def _stacked(*batches):
    return jax.tree.map(lambda *x: jnp.stack(x), *batches)


def _per_update(rng, b, n=CFG.critic_updates):
    """One fresh batch per critic update, stacked as cta_cycle takes them."""
    return _stacked(*[_bandit_batch(rng, b) for _ in range(n)])


@pytest.fixture(scope="module")
def agent():
    rng = np.random.default_rng(0)
    graphs, state = init_sac(CFG, _obs(rng, 1), A, jax.random.key(0))
    return graphs, state, make_sac_learner(graphs)


def test_sac_learns_the_best_action_of_a_contextual_bandit(agent):
    graphs, state, learner = agent
    rng = np.random.default_rng(1)
    test_obs = _obs(np.random.default_rng(2), 256)

    def error(s):
        return float(
            jnp.mean(jnp.abs(learner.act(s, test_obs, jax.random.key(0), deterministic=True) - _target(test_obs)))
        )

    before = error(state)
    state = jax.tree.map(jnp.copy, state)  # cta_cycle donates its state
    for i in range(600):
        state, m = learner.cta_cycle(state, _per_update(rng, CFG.batch), jax.random.key(i))
    after = error(state)
    assert np.isfinite(float(m["td_loss"])) and after < 0.5 * before and after < 0.12, (before, after)


@pytest.mark.parametrize("target,rises", [(10.0, True), (-100.0, False)])
def test_temperature_rises_below_the_target_entropy_and_falls_above(agent, target, rises):
    graphs, state, _ = agent
    import dataclasses

    g = dataclasses.replace(graphs, cfg=dataclasses.replace(CFG, target_entropy=target))
    out, m = make_sac_learner(g).cta_cycle(
        jax.tree.map(jnp.copy, state), _per_update(np.random.default_rng(6), 16), jax.random.key(0)
    )
    assert (float(out.log_alpha) > float(state.log_alpha)) == rises


def test_jit_matches_no_jit_and_the_cycle_moves_every_part(agent):
    graphs, state, _ = agent
    batch = _per_update(np.random.default_rng(3), 16)
    ref, m_ref = make_sac_learner(graphs, jit=False).cta_cycle(state, batch, jax.random.key(5))
    out, m = make_sac_learner(graphs).cta_cycle(jax.tree.map(jnp.copy, state), batch, jax.random.key(5))
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(out)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5)

    def changed(x, y):
        return any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y)))

    assert changed(state.actor, ref.actor) and changed(state.critics, ref.critics)
    assert changed(state.target_critics, ref.target_critics) and float(ref.log_alpha) != float(state.log_alpha)
    assert int(ref.step) == int(state.step) + 1


def test_image_encoder_is_trained_by_the_critic():
    rng = np.random.default_rng(4)
    graphs, state = init_sac(CFG, _obs(rng, 1, images=True), A, jax.random.key(1))
    obs = _obs(rng, 8, images=True)
    a = jnp.asarray(rng.uniform(-1, 1, (8, A)).astype(np.float32))
    batch = StepBatch(obs=obs, action=a, reward=jnp.ones((8,)), next_obs=obs, done=jnp.ones((8,)), mask=jnp.ones((8,)))
    out, m = make_sac_learner(graphs).cta_cycle(
        jax.tree.map(jnp.copy, state), _stacked(batch, batch), jax.random.key(0)
    )
    moved = [not np.allclose(x, y) for x, y in zip(jax.tree.leaves(state.encoder), jax.tree.leaves(out.encoder))]
    assert all(moved) and np.isfinite(float(m["td_loss"]))  # every CNN layer gets the critic's gradient


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="even batch"):
        SACConfig(batch=3)


def test_each_critic_update_reads_its_own_batch(agent):
    """SERL draws a fresh batch per update: cycle i's first critic update reads batches[0] only and
    the joint update batches[1] only, so swapping either batch changes the result, and a cycle
    given one batch per update of the wrong count is refused."""
    graphs, state, learner = agent
    rng = np.random.default_rng(8)
    b1, b2 = _bandit_batch(rng, 16), _bandit_batch(rng, 16)

    def run(*bs):
        return learner.cta_cycle(jax.tree.map(jnp.copy, state), _stacked(*bs), jax.random.key(3))[0]

    both, first_only, second_only = run(b1, b2), run(b1, b1), run(b2, b2)

    def same(x, y):
        return all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y)))

    assert not same(both.critics, first_only.critics) and not same(both.critics, second_only.critics)
    assert not same(both.actor, first_only.actor)  # the actor reads the joint update's batch
    with pytest.raises(ValueError, match="one batch per critic update"):
        learner.cta_cycle(jax.tree.map(jnp.copy, state), _stacked(b1, b1, b2), jax.random.key(3))
    with pytest.raises(ValueError, match="one batch per critic update"):
        learner.cta_cycle(jax.tree.map(jnp.copy, state), b1, jax.random.key(3))
