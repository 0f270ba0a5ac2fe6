"""The HIL-SERL baseline's SAC terms (acob.losses): squashed-Gaussian log-density, actor, temperature."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from acob.losses import sac_actor_loss, sac_temperature_loss, tanh_gaussian_log_prob, td_target


@settings(max_examples=25, deadline=None)
@given(mean=st.floats(-2, 2), log_std=st.floats(-1.5, 0.7))
def test_the_squashed_density_integrates_to_one_and_is_the_change_of_variables(mean, log_std):
    a = jnp.linspace(-1 + 1e-6, 1 - 1e-6, 200001)
    u = jnp.arctanh(a)
    lp = tanh_gaussian_log_prob(jnp.full((a.size, 1), mean), jnp.full((a.size, 1), log_std), u[:, None])
    mass = float(jnp.sum(jnp.exp(lp)) * (a[1] - a[0]))
    assert abs(mass - 1.0) < 2e-2, mass
    # change of variables by hand at a few points: N(u) / (1 - tanh(u)^2)
    pts = jnp.array([-3.0, -0.5, 0.0, 0.7, 4.0])
    std = np.exp(log_std)
    want = -0.5 * ((pts - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi)) - np.log(1 - np.tanh(pts) ** 2)
    got = tanh_gaussian_log_prob(jnp.full((5, 1), mean), jnp.full((5, 1), log_std), pts[:, None])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_the_log_det_stays_finite_where_tanh_saturates():
    lp = tanh_gaussian_log_prob(jnp.zeros((1, 2)), jnp.zeros((1, 2)), jnp.array([[30.0, -30.0]]))
    assert np.isfinite(np.asarray(lp)).all()


def test_actor_loss_climbs_the_min_critic_and_pays_for_log_prob():
    q = jnp.array([[1.0, 2.0], [0.5, 3.0]])
    lp = jnp.array([0.1, -0.2])
    g_q, g_lp, g_a = jax.grad(lambda q, lp, a: sac_actor_loss(q, lp, a, jnp.ones(2)), argnums=(0, 1, 2))(q, lp, 0.3)
    np.testing.assert_allclose(g_q, [[0.0, -0.5], [-0.5, 0.0]])  # only the smaller critic of each row
    np.testing.assert_allclose(g_lp, [0.15, 0.15])
    assert float(g_a) == 0.0  # the temperature is not the actor's


@settings(max_examples=25, deadline=None)
@given(log_alpha=st.floats(-3, 1), entropy=st.floats(-5, 5), target=st.floats(-5, 5))
def test_temperature_rises_below_the_entropy_target_and_falls_above(log_alpha, entropy, target):
    lp = jnp.full((4,), -entropy)
    g = float(jax.grad(sac_temperature_loss)(jnp.asarray(log_alpha), lp, target, jnp.ones(4)))
    if entropy < target - 1e-3:
        assert g < 0  # gradient descent raises log alpha
    elif entropy > target + 1e-3:
        assert g > 0


def test_the_soft_target_is_td_target_on_q_minus_alpha_log_pi():
    r, d = jnp.array([[0.0, 1.0]]), jnp.array([0.0])
    q_next, lp_next, alpha, gamma = jnp.array([[2.0], [1.5]]), jnp.array([0.4]), 0.5, 0.9
    y = td_target(r, d, q_next - alpha * lp_next[None], gamma)
    np.testing.assert_allclose(y, [0.9 + 0.81 * (1.5 - 0.2)], rtol=1e-6)
