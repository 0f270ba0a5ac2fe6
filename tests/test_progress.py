"""robo_dopamine's process reward (acob/progress.py): a progress model fitted on one demonstration,
the reward it gives, its file, and the learner's TD target reading it instead of the stored reward."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acob import progress
from acob.config import ACoBConfig
from acob.learner import make_learner
from tests.conftest import fresh_acob_state, make_batch


def _demo_features(T=30, F=12, seed=0):
    """Features of a demonstration whose state drifts along a direction as the task proceeds."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=F)
    t = np.linspace(0.0, 1.0, T)[:, None]
    return (t * direction + 0.02 * rng.normal(size=(T, F))).astype(np.float32), direction


def test_the_fitted_progress_rises_along_the_demonstration_and_its_reward_sums_to_the_rise():
    feat, direction = _demo_features()
    params, mse = progress.fit(feat, steps=400)
    p = np.asarray(progress.predict(params, jnp.asarray(feat)))
    assert mse < 2e-3 and p[0] < 0.1 and p[-1] > 0.9
    assert np.mean(np.diff(p) > 0) > 0.9
    # the reward of each decision is the change of progress; along the demonstration they add up to it
    T = len(feat)
    batch = SimpleNamespace(
        feat=jnp.asarray(feat[:-1]), feat_next=jnp.asarray(feat[1:]), rewards=jnp.full((T - 1, 3), 5.0)
    )
    r = np.asarray(progress.reward_fn(params)(batch))
    assert r.shape == (T - 1, 3) and np.all(r[:, :2] == 0.0)  # credited to the last executed period
    np.testing.assert_allclose(r[:, -1].sum(), p[-1] - p[0], atol=1e-5)
    # a state the demonstration never saw far along its direction is judged further along; one
    # moving backwards earns a negative reward
    ahead = np.asarray(progress.predict(params, jnp.asarray(feat[T // 2] + 0.3 * direction)[None]))[0]
    assert ahead > p[T // 2]
    batch.feat, batch.feat_next = jnp.asarray(feat[1:]), jnp.asarray(feat[:-1])
    assert float(progress.reward_fn(params)(batch)[:, -1].sum()) < -0.8


def test_the_model_file_round_trips_and_a_bad_one_is_refused(tmp_path):
    feat, _ = _demo_features(T=8)
    params, _ = progress.fit(feat, steps=50)
    path = str(tmp_path / "progress_model.npz")
    progress.save(path, params)
    back = progress.load(path)
    x = jnp.asarray(feat)
    np.testing.assert_allclose(progress.predict(back, x), progress.predict(params, x), atol=1e-6)
    np.savez(str(tmp_path / "bad.npz"), mu=np.zeros(3))
    with pytest.raises(ValueError, match="missing"):
        progress.load(str(tmp_path / "bad.npz"))
    np.savez(str(tmp_path / "nan.npz"), **{k: np.full_like(np.asarray(v), np.nan) for k, v in params.items()})
    with pytest.raises(ValueError, match="non-finite"):
        progress.load(str(tmp_path / "nan.npz"))
    with pytest.raises(ValueError, match="at least 2"):
        progress.fit(feat[:1])
    with pytest.raises(ValueError, match="not finite"):
        progress.fit(np.full_like(feat, np.nan))


def test_the_td_target_reads_the_learned_reward_and_not_the_stored_one(tiny_cfg, tiny_models, tiny_vla):
    graphs, _ = tiny_models
    batch = make_batch(tiny_cfg, tiny_vla, batch=6, seed=2)

    def constant(b):
        return jnp.zeros_like(b.rewards).at[:, -1].set(0.7)

    learned = make_learner(graphs, ACoBConfig(), jit=False, reward=constant)
    stored = make_learner(graphs, ACoBConfig(), jit=False)
    rng = jax.random.key(4)

    def td(learner, b):
        return float(learner.critic_warmup(fresh_acob_state(tiny_models), b, rng)[1]["td_loss"])

    a = td(learned, batch)
    assert td(learned, batch.replace(rewards=batch.rewards * 0.0 + 3.0)) == pytest.approx(a, rel=1e-6)
    assert td(stored, batch.replace(rewards=constant(batch))) == pytest.approx(a, rel=1e-6)
    assert td(stored, batch) != pytest.approx(a, rel=1e-3)
