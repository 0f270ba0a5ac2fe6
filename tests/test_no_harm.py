"""First, do no harm: fed data that Stage I already fits, Stage II keeps Stage I's executed actions.

A tiny Stage-I policy imitates a precise chunk a*(x) with a gripper dim (open or closed per state,
outside L_ref's P_b as a real platform's gripper is). Stage II is then fed only what that
policy already does well: its own chunks, executed and successful (no corrections), and the
demonstrations. The critic learns nothing that tells actions apart (every transition
succeeds), so a learner that follows it anyway moves the policy (the relative-advantage term
alone, with Eq. 12's margins larger than the value scale, does); the default objective must
not: after 120 CTA cycles its executed steps stay within a small bound of Stage I's, the
gripper's included.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acob import policy
from acob.config import ACoBConfig, get_preset
from acob.learner import make_learner
from acob.state import init_acob, init_il
from acob.tokenizer import ByteTokenizer
from acob.types import ILBatch, Observation, Transition

N, CYCLES, EXEC = 64, 120, 2
ARM, GRIP = slice(0, 6), 6
ARM_BOUND = 0.025  # the arm's mean drift a harmless Stage II stays under (model units)


@pytest.fixture(scope="module")
def stage1():
    cfg = get_preset("tiny", body_action_dims=(0, 1, 2, 3, 4, 5), critic_action_steps=EXEC)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(N, cfg.privileged_dim)).astype(np.float32)
    w = rng.normal(size=(cfg.privileged_dim, cfg.action_dim)).astype(np.float32) / np.sqrt(cfg.privileged_dim)
    target = np.repeat(np.tanh(x @ w)[:, None, :] * 0.5, cfg.horizon, axis=1).astype(np.float32)
    target[..., GRIP] = np.where(x[:, :1] > 0, 1.0, -1.0)
    ids, mask = ByteTokenizer(cfg.max_text_tokens).encode("insert")
    obs = jax.tree.map(
        jnp.asarray,
        Observation(
            tokens=np.repeat(ids[None], N, 0),
            token_mask=np.repeat(mask[None], N, 0),
            state=rng.uniform(-1, 1, (N, cfg.state_dim)).astype(np.float32),
            privileged=x,
        ),
    )
    base = ACoBConfig(il_lr=3e-3)
    key = jax.random.key(0)
    graphs, il = init_il(cfg, base, key)
    learner = make_learner(graphs, base)
    for i in range(300):
        il, _ = learner.il_step(il, ILBatch(obs=obs, actions=jnp.asarray(target)), jax.random.fold_in(key, i))
    ctx, feat = policy.encode(graphs, il.params["prefix"], obs)
    return cfg, graphs, il, obs, ctx, feat, target


def _drift(stage1, acob: ACoBConfig) -> tuple[float, float, float]:
    """(arm drift, gripper drift, Stage I's own noise floor on the arm) after CYCLES cycles."""
    cfg, graphs, il, obs, ctx, feat, target = stage1
    learner = make_learner(graphs, acob)
    state = init_acob(graphs, il, acob, jax.random.key(1))
    own = np.asarray(learner.sample(state.lora, state.expert, ctx, jax.random.normal(jax.random.key(5), target.shape)))
    rng = np.random.default_rng(1)

    def batch():
        s = rng.integers(0, N, 32)
        sub = jax.tree.map(lambda c: c[:, s] if c.ndim == 5 else c[s], ctx)
        # Half the batch its own successful executions, half the demonstrations' chunks.
        demo = rng.random(32) < 0.5
        a = jnp.asarray(np.where(demo[:, None, None], target[s], own[s]))
        return Transition(
            ctx=sub,
            ctx_next=sub,
            feat=feat[s],
            state=obs.state[s],
            feat_next=feat[s],
            state_next=obs.state[s],
            a_prop=a,
            a_exec=a,
            intervened=jnp.zeros(32),
            c=jnp.zeros(32),
            rewards=jnp.zeros((32, 3)).at[:, -1].set(1.0),
            done=jnp.ones(32),
            rl_mask=jnp.ones(32),
            success=jnp.ones(32),
        )

    key = jax.random.key(2)
    for i in range(50):
        state, _ = learner.critic_warmup(state, batch(), jax.random.fold_in(key, i))
    for i in range(CYCLES):
        state, m = learner.cta_cycle(state, batch(), jax.random.fold_in(key, 1000 + i))
    assert np.isfinite(float(m["actor_loss"]))
    eps = jax.random.normal(jax.random.key(3), target.shape)
    a = np.asarray(learner.sample(state.lora, state.expert, ctx, eps))[:, :EXEC]
    ref = np.asarray(learner.sample(state.lora_ref, state.expert, ctx, eps))[:, :EXEC]
    ref2 = np.asarray(
        learner.sample(state.lora_ref, state.expert, ctx, jax.random.normal(jax.random.key(4), target.shape))
    )[:, :EXEC]
    d = np.abs(a - ref)
    return float(d[..., ARM].mean()), float(d[..., GRIP].mean()), float(np.abs(ref2 - ref)[..., ARM].mean())


def test_stage2_keeps_what_stage1_does_well(stage1):
    arm, grip, floor = _drift(stage1, ACoBConfig())
    # Measured on this CPU: arm 0.011, gripper 0.032, against 0.037 on the arm between two noise
    # draws of Stage I (after 200 cycles: arm 0.014, gripper 0.046).
    assert arm < 0.5 * floor and arm < ARM_BOUND, (arm, floor)
    assert grip < 0.1, grip


def test_the_bound_catches_an_objective_that_follows_an_uninformed_critic(stage1):
    """The same harness with the relative-advantage term alone and Eq. 12's fixed margins: the
    policy walks away along the critic's gradient (0.053 after 120 cycles, 0.096 after 200,
    still rising), more than 1.6 times the bound the default objective keeps."""
    arm, _, floor = _drift(stage1, ACoBConfig(actor_weights=(0.0, 1.0, 0.0), rel_scale="fixed"))
    assert arm > 1.6 * ARM_BOUND and arm > floor, (arm, floor)
