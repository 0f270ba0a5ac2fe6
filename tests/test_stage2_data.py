"""Stage-II data reach the learner consistently: the critic scores clipped chunks, BC reads its
own target, and the control arm's learner never changes theta."""

import jax
import jax.numpy as jnp
import numpy as np

from acob.config import ACoBConfig
from acob.critic import critic_action_repr
from acob.learner import make_learner
from tests.conftest import fresh_acob_state, make_batch


def test_the_critic_scores_every_chunk_as_the_clipped_action_it_would_execute():
    a = jnp.asarray(np.random.default_rng(0).normal(0, 2.0, (4, 5, 3)), jnp.float32)
    np.testing.assert_array_equal(critic_action_repr(a, (0, 2), 3), critic_action_repr(jnp.clip(a, -1, 1), (0, 2), 3))
    assert float(jnp.abs(critic_action_repr(a, (0, 1, 2))).max()) <= 1.0


def test_bc_imitates_bc_target_and_the_critic_reads_a_exec(tiny_cfg, tiny_models, tiny_vla):
    graphs, _ = tiny_models
    learner = make_learner(graphs, ACoBConfig(), jit=False)
    batch = make_batch(tiny_cfg, tiny_vla, batch=6, seed=4)
    label = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, batch.a_exec.shape), jnp.float32)
    rng = jax.random.key(3)

    def bc(b):
        return float(learner.actor_update(fresh_acob_state(tiny_models), b, rng)[1]["bc_loss"])

    def td(b):
        return float(learner.critic_update(fresh_acob_state(tiny_models), b, rng)[1]["td_loss"])

    with_label = batch.replace(a_bc=label)
    np.testing.assert_allclose(bc(with_label), bc(batch.replace(a_exec=label)), rtol=1e-5)
    assert abs(bc(with_label) - bc(batch)) > 1e-3
    np.testing.assert_allclose(td(with_label), td(batch), rtol=1e-6)  # the critic never reads a_bc


def test_the_control_arm_never_changes_theta(tiny_cfg, tiny_models, tiny_vla):
    graphs, _ = tiny_models
    learner = make_learner(graphs, ACoBConfig(freeze_policy=True))
    s = fresh_acob_state(tiny_models)
    lora0, critic0 = jax.tree.map(jnp.array, (s.lora, s.critic))
    for i in range(3):
        s, m = learner.cta_cycle(s, make_batch(tiny_cfg, tiny_vla, batch=6, seed=10 + i), jax.random.key(i))
    assert all(bool(jnp.all(a == b)) for a, b in zip(jax.tree.leaves(s.lora), jax.tree.leaves(lora0)))
    assert not all(bool(jnp.all(a == b)) for a, b in zip(jax.tree.leaves(s.critic), jax.tree.leaves(critic0)))
    assert int(s.step) == 3 and float(m["actor_grad_norm"]) > 0  # the updates ran; only theta stayed
