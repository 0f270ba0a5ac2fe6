"""ConRFT's pieces (experiments.methods 'conrft'): Monte Carlo returns, the Cal-QL critic term, the
corrections-only BC mask, and the offline stage that runs before the robot's first policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acob import losses
from acob.config import ACoBConfig
from acob.learner import make_learner
from stream.buffers import chunk_returns
from tests.conftest import fresh_acob_state, make_batch


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 12), st.integers(1, 4), st.floats(0.5, 1.0), st.integers(0, 2**31 - 1))
def test_chunk_returns_are_the_fixed_point_of_the_chunk_td_target(t, he, gamma, seed):
    """G_t = y_t(G_{t+1}): the Monte Carlo return is what losses.td_target makes of the next one."""
    rng = np.random.default_rng(seed)
    rewards = rng.uniform(0, 1, (t, he)).astype(np.float32)
    done = np.zeros(t, np.float32)
    done[-1] = float(rng.uniform() < 0.5)  # a truncated episode ends without done
    g = chunk_returns(rewards, done, gamma)
    nxt = np.append(g[1:], 0.0)
    y = losses.td_target(jnp.asarray(rewards), jnp.asarray(done), jnp.asarray(nxt[None]), gamma)
    np.testing.assert_allclose(g, np.asarray(y), rtol=1e-5, atol=1e-6)


def test_chunk_returns_of_a_sparse_success():
    rewards = np.zeros((4, 3), np.float32)
    rewards[-1, 1] = 1.0  # success two periods into the last (partly executed) chunk
    g = chunk_returns(rewards, np.array([0, 0, 0, 1.0]), 0.9)
    np.testing.assert_allclose(g, [0.9**10, 0.9**7, 0.9**4, 0.9**1], rtol=1e-6)
    with pytest.raises(ValueError, match="rewards must be"):
        chunk_returns(np.zeros(4), np.zeros(4), 0.9)


@pytest.fixture(scope="module")
def cql_learners(tiny_models):
    graphs, _ = tiny_models
    base = ACoBConfig(lambda_rank=0.0, critic_lr=3e-3)  # large steps: a clear effect in few updates
    return {a: make_learner(graphs, base.replace(cql_alpha=a, cql_actions=3)) for a in (0.0, 1.0)}


def _policy_q_gap(state, graphs, batch, key):
    """Mean over the batch of Q(s, a ~ pi) - Q(s, a_data), ensemble-averaged."""
    from flax import nnx

    from acob import policy
    from acob.critic import critic_action_repr

    cfg = graphs.model
    critic = nnx.merge(graphs.critic, state.critic)

    def rep(a):
        return critic_action_repr(a, cfg.critic_dims(), cfg.critic_steps())

    a_pi = policy.sample(graphs, state.expert, state.lora, batch.ctx, jax.random.normal(key, batch.a_exec.shape))
    q_pi = critic(batch.feat, batch.state, rep(a_pi)).q
    q_d = critic(batch.feat, batch.state, rep(batch.a_exec)).q
    return float(jnp.mean(q_pi - q_d))


def test_cal_ql_pushes_policy_action_values_below_the_data_and_needs_mc_returns(
    tiny_cfg, tiny_models, tiny_vla, cql_learners
):
    graphs, _ = tiny_models
    batch = make_batch(tiny_cfg, tiny_vla, batch=8, seed=3)
    with pytest.raises(KeyError, match="mc_return"):
        cql_learners[1.0].critic_update(fresh_acob_state(tiny_models), batch, jax.random.key(0))
    # A floor far below every Q: the calibration never binds, so this is CQL's push alone.
    batch = batch.replace(mc_return=jnp.full((8,), -100.0))
    gaps = {}
    for alpha, lr in cql_learners.items():
        state = fresh_acob_state(tiny_models)
        for i in range(20):
            state, m = lr.critic_update(state, batch, jax.random.key(i))
        gaps[alpha] = _policy_q_gap(state, graphs, batch, jax.random.key(99))
        assert ("cql_penalty" in m) == (alpha > 0)
    assert gaps[1.0] < gaps[0.0] - 0.1, gaps


def test_cal_ql_floor_stops_the_push_at_the_monte_carlo_return(tiny_cfg, tiny_models, tiny_vla, cql_learners):
    """With the floor above every Q, each of the M = 3 x cql_actions sampled values (uniform, theta's
    at z_t and at z_{t+1}) sits at V_mu, so the penalty is log(M e^V_mu + e^Q(s,a)) - log(M + 1)
    - Q(s, a) = V_mu + log(M / (M + 1)) - Q(s, a) (e^Q(s,a) is negligible beside e^50): nothing
    pushes a sampled action's value below what the demonstrations reached."""
    batch = make_batch(tiny_cfg, tiny_vla, batch=8, seed=4).replace(mc_return=jnp.full((8,), 50.0))
    state = fresh_acob_state(tiny_models)
    _, m = cql_learners[1.0].critic_update(state, batch, jax.random.key(0))
    q_data, n = float(m["q_mean"]), 3 * 3
    assert float(m["cql_penalty"]) == pytest.approx(50.0 + np.log(n / (n + 1)) - q_data, abs=1e-3)


def test_corrections_bc_mask_ignores_successful_autonomous_steps(tiny_cfg, tiny_models, tiny_vla):
    """bc_mask='corrections' imitates the corrections only: a batch of successful autonomous
    steps (ACoB's behaviour mask would imitate all of them) gives no BC term at all."""
    graphs, _ = tiny_models
    lr = make_learner(graphs, ACoBConfig(bc_mask="corrections"))
    state = fresh_acob_state(tiny_models)
    out = {}
    for corrections in (False, True):
        batch = make_batch(tiny_cfg, tiny_vla, batch=8, seed=5, corrections=corrections)
        batch = batch.replace(success=jnp.ones((8,)))
        assert (float(jnp.sum(batch.c)) > 0) == corrections
        _, m = lr.actor_update(jax.tree.map(jnp.copy, state), batch, jax.random.key(0))
        out[corrections] = float(m["bc_loss"])
    assert out[False] == 0.0 and out[True] > 0


def test_offline_stage_runs_on_the_demos_before_the_first_policy_and_resumes(tmp_path, tiny_models):
    """conrft: Cal-QL cycles on the preloaded demos alone, nothing published until they are
    done (the actor cannot act before), checkpointed and resumed, then TD-only online cycles."""
    import threading

    from experiments.methods import method_spec
    from stream.launch import init_run, learner_main, load_run
    from stream.layout import RunLayout
    from stream.learner_loop import StreamConfig
    from stream.policy import FileTransport
    from stream.task_io import preload_demos
    from tests.test_demo_preload import write_stand_in_demos

    demos, cfg, il, graphs, io, overrides = write_stand_in_demos(tmp_path / "demos")
    spec = method_spec("conrft")
    off = spec.offline.replace(cql_actions=2)
    sc = StreamConfig(batch=4, warmup_steps=2, n_pub=1, checkpoint_every=2, unpaced_episodes=3, offline_cycles=3)
    run_dir = str(tmp_path / "stream")
    init_run(
        run_dir,
        preset="tiny",
        env_factory="none",
        model_overrides=overrides,
        acob=spec.acob,
        acob_offline=off,
        stream=sc,
        il_state=il,
    )
    r = load_run(run_dir)
    assert r.acob_offline == off and r.acob.cql_alpha == 0 and r.acob_offline.cql_alpha > 0
    preload_demos(run_dir, demos, cfg, spec.acob, il, graphs, io, r.codec, executed_steps=3, as_corrections=True)
    transport = FileTransport(RunLayout(run_dir).policy)

    stop, seen = threading.Event(), []

    def stop_at_two(step, m):
        seen.append((step, "cql_penalty" in m))
        if step == 2:
            stop.set()

    out = learner_main(run_dir, stop=stop, on_metrics=stop_at_two, log=lambda s: None)
    assert not out["ready"] and seen == [(1, True), (2, True)]
    assert transport.latest_version() is None  # killed mid-stage: the actor still has no policy

    seen.clear()
    out = learner_main(
        run_dir, max_cycles=2, on_metrics=lambda step, m: seen.append((step, "cql_penalty" in m)), log=lambda s: None
    )
    assert seen == [(3, True), (4, False), (5, False)]  # resumed at update 2's checkpoint
    assert out["step"] == 5 and [v.step for v in transport.versions()][0] == 3
