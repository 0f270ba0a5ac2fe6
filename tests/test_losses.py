"""Property tests for the ACoB loss math (acob/losses.py, paper Eqs. 6-15).

Every function is checked against a small float64 numpy reference, plus the
structural properties the algorithm relies on: stop-gradients, empty masks,
terminal bootstraps, batch-permutation equivariance, the rank-loss margin and
the all-critics-agree behaviour of the pessimistic relative advantage.

Continuous inputs are drawn from a numpy RNG seeded by hypothesis; masks and
flags are drawn by hypothesis directly so that failures shrink to readable
cases. JAX runs in float32 on CPU, eagerly (no per-example re-jitting).
"""

from __future__ import annotations

import functools
import os
from types import SimpleNamespace

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from acob import losses as L  # noqa: E402

SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
RTOL, ATOL = 1e-5, 1e-5

seeds = st.integers(0, 2**32 - 1)
ks = st.integers(1, 4)
bs = st.integers(1, 8)
hs = st.integers(1, 4)
ds = st.integers(1, 4)


def f32(lo: float, hi: float):
    """Finite float32 values in [lo, hi] (bounds rounded inward to float32)."""
    lo32, hi32 = np.float32(lo), np.float32(hi)
    lo32 = lo32 if lo32 >= lo else np.nextafter(lo32, np.float32(np.inf))
    hi32 = hi32 if hi32 <= hi else np.nextafter(hi32, np.float32(-np.inf))
    return st.floats(float(lo32), float(hi32), width=32, allow_nan=False, allow_infinity=False)


def masks(b: int, min_on: int = 0):
    """A {0,1} float32 mask of length b with at least ``min_on`` ones."""
    return (
        st.lists(st.booleans(), min_size=b, max_size=b)
        .filter(lambda m: sum(m) >= min_on)
        .map(lambda m: np.asarray(m, dtype=np.float32))
    )


def normal(rng: np.random.Generator, *shape, scale: float = 1.0) -> np.ndarray:
    return (scale * rng.standard_normal(shape)).astype(np.float32)


def close(actual, expected, rtol=RTOL, atol=ATOL):
    np.testing.assert_allclose(np.asarray(actual, dtype=np.float64), expected, rtol=rtol, atol=atol)


def exactly_zero(x):
    x = np.asarray(x)
    assert np.all(np.isfinite(x)), x
    assert np.all(x == 0.0), x


# --------------------------------------------------------------------------- numpy references


def ref_masked_mean(x, m):
    x, m = np.asarray(x, np.float64), np.asarray(m, np.float64)
    keep = m > 0
    return float(np.sum(np.where(keep, m * np.where(keep, x, 0.0), 0.0)) / max(m.sum(), 1.0))


def ref_td_target(r, done, qn, gamma):
    r, done, qn = (np.asarray(a, np.float64) for a in (r, done, qn))
    h = r.shape[1]
    ret = np.sum(r * gamma ** np.arange(h)[None, :], axis=1)
    return ret + gamma**h * (1.0 - done) * qn.min(axis=0)


def ref_td_loss(q, y, m):
    q, y = np.asarray(q, np.float64), np.asarray(y, np.float64)
    keep = np.asarray(m) > 0
    err = np.mean((np.where(keep[None], q, 0.0) - np.where(keep, y, 0.0)[None]) ** 2, axis=0)
    return ref_masked_mean(err, m)


def ref_correction_flags(a_exec, a_prop, intervened, eps):
    dist = np.linalg.norm(np.asarray(a_exec, np.float64) - np.asarray(a_prop, np.float64), axis=-1)
    return ((np.asarray(intervened) > 0) & (dist > eps)).astype(np.float64)


def ref_rank_loss(adv_exec, adv_prop, c, margin):
    gap = np.asarray(adv_exec, np.float64) - np.asarray(adv_prop, np.float64)
    per = np.mean(np.maximum(margin - gap, 0.0) ** 2, axis=0)
    return ref_masked_mean(per, c)


def ref_baseline(adv_ref, adv_prop, c):
    """b_{t,k}: A_ref without a correction, max(A_ref, A_prop) with one."""
    adv_ref, adv_prop = np.asarray(adv_ref, np.float64), np.asarray(adv_prop, np.float64)
    return np.where(np.asarray(c)[None, :] > 0, np.maximum(adv_ref, adv_prop), adv_ref)


def ref_relative_advantage(adv_theta, adv_ref, adv_prop, c):
    """Eq. 11 literally: b = A_ref + c [A_prop - A_ref]_+,  Delta = min_k (A_theta - b)."""
    adv_theta, adv_ref, adv_prop = (np.asarray(a, np.float64) for a in (adv_theta, adv_ref, adv_prop))
    b = adv_ref + np.asarray(c, np.float64)[None, :] * np.maximum(adv_prop - adv_ref, 0.0)
    return np.min(adv_theta - b, axis=0)


def ref_relative_loss(delta, margin, kappa, m):
    per = kappa * np.logaddexp(0.0, (margin - np.asarray(delta, np.float64)) / kappa)
    return ref_masked_mean(per, m)


def ref_flow_bc(v, noise, actions, m):
    v, noise, actions = (np.asarray(a, np.float64) for a in (v, noise, actions))
    _, h, d = v.shape
    per = np.sum((v - (noise - actions)) ** 2, axis=(1, 2)) / (h * d)
    return ref_masked_mean(per, m)


def ref_reference_loss(a_theta, a_ref, body):
    body = np.asarray(body, bool)
    d_b = int(body.sum())
    if d_b == 0:
        return 0.0
    diff = (np.asarray(a_theta, np.float64) - np.asarray(a_ref, np.float64))[..., body]
    h = diff.shape[1]
    return float(np.mean(np.sum(diff**2, axis=(1, 2)) / (h * d_b)))


# Jitted once per shape: compiling one program per new shape is much faster on
# CPU than dispatching every primitive of an eager gradient for a new shape.
_STATIC = {"relative_loss": ("kappa",)}
J = SimpleNamespace(
    **{
        n: jax.jit(getattr(L, n), static_argnames=_STATIC.get(n, ()))
        for n in L.__all__
        if n not in ("critic_loss", "actor_loss")
    }
)


@functools.cache
def jgrad(name: str, argnums=0):
    return jax.jit(jax.grad(getattr(L, name), argnums=argnums), static_argnames=_STATIC.get(name, ()))


# --------------------------------------------------------------------------- masked_mean


@SETTINGS
@given(st.data(), bs)
def test_masked_mean_matches_reference(data, b):
    x = data.draw(hnp.arrays(np.float32, (b,), elements=f32(-100, 100)))
    m = data.draw(masks(b))
    close(J.masked_mean(x, m), ref_masked_mean(x, m))
    # Gradient is mask / max(sum(mask), 1).
    close(jgrad("masked_mean")(x, m), m / max(m.sum(), 1.0), atol=1e-7)
    # Fractional weights are a weighted mean.
    w = data.draw(hnp.arrays(np.float32, (b,), elements=f32(0, 1)))
    close(J.masked_mean(x, w), ref_masked_mean(x, w))


@SETTINGS
@given(st.data(), bs, st.sampled_from([np.nan, np.inf, -np.inf]))
def test_masked_mean_ignores_nonfinite_masked_rows(data, b, bad):
    x = data.draw(hnp.arrays(np.float32, (b,), elements=f32(-100, 100)))
    m = data.draw(masks(b))
    x_bad = np.where(m > 0, x, bad).astype(np.float32)
    out = J.masked_mean(x_bad, m)
    assert np.isfinite(out)
    close(out, ref_masked_mean(x, m))
    g = np.asarray(jgrad("masked_mean")(x_bad, m))
    assert np.all(np.isfinite(g))
    exactly_zero(g[m == 0])
    if m.sum() == 0:
        exactly_zero(out)


# --------------------------------------------------------------------------- td_target / td_loss


@SETTINGS
@given(seeds, ks, bs, hs, f32(0.0, 1.0), st.data())
def test_td_target_matches_reference_and_done_removes_bootstrap(seed, k, b, h, gamma, data):
    rng = np.random.default_rng(seed)
    r = normal(rng, b, h)
    qn = normal(rng, k, b, scale=10.0)
    done = data.draw(masks(b))
    y = np.asarray(J.td_target(r, done, qn, gamma))
    close(y, ref_td_target(r, done, qn, gamma))

    # done=1: y is the discounted reward sum, whatever q_next_target holds.
    disc = np.sum(r.astype(np.float64) * float(gamma) ** np.arange(h)[None, :], axis=1)
    qn2 = normal(rng, k, b, scale=1e3)
    y2 = np.asarray(J.td_target(r, done, qn2, gamma))
    d1 = done > 0
    close(y[d1], disc[d1])
    np.testing.assert_array_equal(y[d1], y2[d1])
    # done=0 with gamma > 0: the bootstrap min_k q does matter.
    if gamma > 0.05 and (~d1).any():
        close(y2[~d1] - disc[~d1], float(gamma) ** h * qn2.astype(np.float64).min(0)[~d1], rtol=1e-4, atol=1e-3)


def test_td_target_bootstrap_uses_pessimistic_min():
    r = np.zeros((1, 2), np.float32)
    qn = np.array([[5.0], [2.0], [9.0]], np.float32)
    y = J.td_target(r, np.zeros(1, np.float32), qn, 0.5)
    close(y, [0.25 * 2.0])


@SETTINGS
@given(seeds, ks, bs, st.data())
def test_td_loss_matches_reference_and_gradients(seed, k, b, data):
    rng = np.random.default_rng(seed)
    q, y = normal(rng, k, b, scale=3.0), normal(rng, b, scale=3.0)
    m = data.draw(masks(b))
    close(J.td_loss(q, y, m), ref_td_loss(q, y, m))
    gq, gy = jgrad("td_loss", (0, 1))(q, y, m)
    exactly_zero(gy)  # sg(y)
    n = max(m.sum(), 1.0)
    close(gq, 2.0 * (q - y[None]) * m[None] / (k * n), atol=1e-6)
    if m.sum() > 0:
        assert np.abs(np.asarray(gq)).max() > 0


@SETTINGS
@given(seeds, ks, bs, st.data(), st.sampled_from([np.nan, np.inf, -np.inf]))
def test_td_loss_masked_rows_with_nonfinite_values(seed, k, b, data, bad):
    rng = np.random.default_rng(seed)
    q, y = normal(rng, k, b), normal(rng, b)
    m = data.draw(masks(b))
    q_bad = np.where(m[None] > 0, q, bad).astype(np.float32)
    y_bad = np.where(m > 0, y, bad).astype(np.float32)
    out = J.td_loss(q_bad, y_bad, m)
    close(out, ref_td_loss(q, y, m))
    gq, gy = jgrad("td_loss", (0, 1))(q_bad, y_bad, m)
    gq = np.asarray(gq)
    assert np.all(np.isfinite(gq)), gq
    exactly_zero(gq[:, m == 0])
    exactly_zero(gy)


# --------------------------------------------------------------------------- empty masks


@SETTINGS
@given(seeds, ks, bs, hs, ds)
def test_empty_masks_give_exact_zero_and_zero_gradients(seed, k, b, h, d):
    rng = np.random.default_rng(seed)
    z = np.zeros(b, np.float32)

    x = normal(rng, b)
    exactly_zero(J.masked_mean(x, z))
    exactly_zero(jgrad("masked_mean")(x, z))

    q, y = normal(rng, k, b), normal(rng, b)
    exactly_zero(J.td_loss(q, y, z))
    for g in jgrad("td_loss", (0, 1))(q, y, z):
        exactly_zero(g)

    ae, ap = normal(rng, k, b), normal(rng, k, b)
    exactly_zero(J.rank_loss(ae, ap, z, 0.5))
    for g in jgrad("rank_loss", (0, 1))(ae, ap, z, 0.5):
        exactly_zero(g)

    delta = normal(rng, b)
    exactly_zero(J.relative_loss(delta, 0.1, 0.5, z))
    exactly_zero(jgrad("relative_loss")(delta, 0.1, 0.5, z))

    v, n, a = normal(rng, b, h, d), normal(rng, b, h, d), normal(rng, b, h, d)
    exactly_zero(J.flow_matching_bc_loss(v, n, a, z))
    for g in jgrad("flow_matching_bc_loss", (0, 1, 2))(v, n, a, z):
        exactly_zero(g)


# --------------------------------------------------------------------------- correction_flags


@SETTINGS
@given(seeds, bs, st.integers(1, 6), f32(0.0, 1.5), st.data())
def test_correction_flags_matches_reference(seed, b, dc, eps, data):
    rng = np.random.default_rng(seed)
    a_exec = normal(rng, b, dc)
    scale = rng.uniform(0.0, 2.0, size=(b, 1)) * (rng.random((b, 1)) > 0.2)  # some rows identical
    a_prop = (a_exec + scale * rng.standard_normal((b, dc))).astype(np.float32)
    intervened = data.draw(masks(b))
    dist = np.linalg.norm(a_exec.astype(np.float64) - a_prop, axis=-1)
    assume(np.all((np.abs(dist - eps) > 1e-4) | (dist == 0)))
    c = np.asarray(J.correction_flags(a_exec, a_prop, intervened, eps))
    assert c.dtype == np.float32
    assert set(np.unique(c)) <= {0.0, 1.0}
    np.testing.assert_array_equal(c, ref_correction_flags(a_exec, a_prop, intervened, eps))
    # Not intervened -> never a correction; identical chunks -> never a correction.
    exactly_zero(J.correction_flags(a_exec, a_prop, np.zeros(b, np.float32), eps))
    exactly_zero(J.correction_flags(a_exec, a_exec, np.ones(b, np.float32), eps))


def test_correction_flags_threshold_is_strict():
    a_exec = np.array([[3.0, 4.0], [0.0, 0.0], [0.0, 5.5]], np.float32)  # dists 5, 0, 5.5 from 0
    a_prop = np.zeros_like(a_exec)
    c = J.correction_flags(a_exec, a_prop, np.ones(3, np.float32), 5.0)
    np.testing.assert_array_equal(c, [0.0, 0.0, 1.0])
    c = J.correction_flags(a_exec, a_prop, np.array([1.0, 1.0, 0.0], np.float32), 4.9)
    np.testing.assert_array_equal(c, [1.0, 0.0, 0.0])


# --------------------------------------------------------------------------- rank_loss / critic_loss


@SETTINGS
@given(seeds, ks, bs, f32(0.0, 2.0), st.data())
def test_rank_loss_matches_reference(seed, k, b, margin, data):
    rng = np.random.default_rng(seed)
    ae, ap = normal(rng, k, b), normal(rng, k, b)
    c = data.draw(masks(b))
    close(J.rank_loss(ae, ap, c, margin), ref_rank_loss(ae, ap, c, margin))
    g_exec, g_prop = jgrad("rank_loss", (0, 1))(ae, ap, c, margin)
    gap = ae.astype(np.float64) - ap
    expect = -2.0 * np.maximum(margin - gap, 0.0) * c[None] / (k * max(c.sum(), 1.0))
    close(g_exec, expect, atol=1e-6)
    close(g_prop, -expect, atol=1e-6)


@SETTINGS
@given(seeds, ks, bs, f32(0.0, 2.0), st.data())
def test_rank_loss_zero_iff_all_critics_clear_margin_on_corrections(seed, k, b, margin, data):
    rng = np.random.default_rng(seed)
    c = data.draw(masks(b))
    ap = normal(rng, k, b)
    slack = np.abs(normal(rng, k, b)) * (rng.random((k, b)) > 0.3)
    ae = (ap + np.float32(margin) + np.float32(0.01) + slack).astype(np.float32)
    # Some entries sit exactly on the margin: gap == margin must still give 0.
    on_edge = rng.random((k, b)) < 0.3
    ap = np.where(on_edge, np.float32(0.0), ap).astype(np.float32)
    ae = np.where(on_edge, np.float32(margin), ae).astype(np.float32)
    # Rows with c=0 are arbitrary, far below the margin.
    ae = np.where(c[None] > 0, ae, ap - 5.0 - np.abs(normal(rng, k, b))).astype(np.float32)
    assert np.all((ae - ap)[:, c > 0] >= np.float32(margin))

    loss = J.rank_loss(ae, ap, c, margin)
    exactly_zero(loss)
    for g in jgrad("rank_loss", (0, 1))(ae, ap, c, margin):
        exactly_zero(g)

    # One critic on one correction row falls below the margin -> positive loss.
    if c.sum() > 0:
        i = int(data.draw(st.sampled_from(np.flatnonzero(c).tolist())))
        kk = data.draw(st.integers(0, k - 1))
        short = data.draw(f32(0.01, 2.0))
        ae2 = ae.copy()
        ae2[kk, i] = ap[kk, i] + np.float32(margin) - np.float32(short)
        gap = float(ae2[kk, i]) - float(ap[kk, i])
        loss2 = float(J.rank_loss(ae2, ap, c, margin))
        assert loss2 > 0
        close(loss2, (margin - gap) ** 2 / (k * c.sum()), rtol=1e-4)
        assert np.abs(np.asarray(jgrad("rank_loss")(ae2, ap, c, margin))).max() > 0


@SETTINGS
@given(seeds, ks, bs, f32(0.0, 2.0), st.data())
def test_rank_loss_ignores_rows_without_correction(seed, k, b, margin, data):
    rng = np.random.default_rng(seed)
    c = data.draw(masks(b))
    ae, ap = normal(rng, k, b), normal(rng, k, b)
    ae2 = np.where(c[None] > 0, ae, normal(rng, k, b, scale=100.0)).astype(np.float32)
    ap2 = np.where(c[None] > 0, ap, normal(rng, k, b, scale=100.0)).astype(np.float32)
    np.testing.assert_array_equal(J.rank_loss(ae, ap, c, margin), J.rank_loss(ae2, ap2, c, margin))


@SETTINGS
@given(f32(-100, 100), f32(0, 100), f32(0, 100))
def test_critic_loss_matches_reference(td, rank, lam):
    close(L.critic_loss(jnp.float32(td), jnp.float32(rank), lam), td + lam * float(rank), rtol=1e-5, atol=1e-3)
    close(L.critic_loss(jnp.float32(td), jnp.float32(rank)), td + 50.0 * float(rank), rtol=1e-5, atol=1e-3)
    g_td, g_rank = jax.grad(L.critic_loss, argnums=(0, 1))(jnp.float32(td), jnp.float32(rank), lam)
    close(g_td, 1.0)
    close(g_rank, lam)


# --------------------------------------------------------------------------- relative advantage / loss


@SETTINGS
@given(seeds, ks, bs, st.data())
def test_relative_advantage_matches_eq11_and_baseline(seed, k, b, data):
    rng = np.random.default_rng(seed)
    th, ar, ap = normal(rng, k, b), normal(rng, k, b), normal(rng, k, b)
    c = data.draw(masks(b))
    delta = np.asarray(J.relative_advantage(th, ar, ap, c))
    close(delta, ref_relative_advantage(th, ar, ap, c))
    # The baseline is max(A_ref, A_prop) under a correction, A_ref otherwise.
    close(delta, np.min(th.astype(np.float64) - ref_baseline(ar, ap, c), axis=0))
    # Without a correction A_prop is irrelevant.
    ap2 = normal(rng, k, b, scale=100.0)
    delta2 = np.asarray(J.relative_advantage(th, ar, ap2, c))
    np.testing.assert_array_equal(delta2[c == 0], delta[c == 0])
    close(
        np.asarray(J.relative_advantage(th, ar, ap, np.zeros(b, np.float32))),
        np.min(th.astype(np.float64) - ar, axis=0),
    )


@SETTINGS
@given(seeds, ks, bs, st.data())
def test_relative_advantage_positive_iff_all_critics_agree(seed, k, b, data):
    # Values on a coarse dyadic grid: all float32 arithmetic is exact and ties occur.
    rng = np.random.default_rng(seed)

    def grid():
        return (rng.integers(-8, 9, size=(k, b)) / 4).astype(np.float32)

    th, ar, ap = grid(), grid(), grid()
    c = data.draw(masks(b))
    # Force some columns where every critic favours the current action.
    agree = rng.random(b) < 0.5
    base = ref_baseline(ar, ap, c).astype(np.float32)
    th = np.where(agree[None], base + np.float32(0.25) + np.abs(grid()), th).astype(np.float32)
    delta = np.asarray(J.relative_advantage(th, ar, ap, c))
    b_np = ref_baseline(ar, ap, c)
    np.testing.assert_array_equal(delta, np.min(th - b_np, axis=0))
    np.testing.assert_array_equal(delta > 0, np.all(th > b_np, axis=0))
    assert np.all(delta[agree] > 0)


@jax.jit
def _grad_weighted_rel_adv(th, ar, ap, c, w):
    return jax.grad(lambda *a: jnp.sum(w * L.relative_advantage(*a, c)), argnums=(0, 1, 2))(th, ar, ap)


@SETTINGS
@given(seeds, ks, bs, st.data())
def test_relative_advantage_gradients(seed, k, b, data):
    rng = np.random.default_rng(seed)
    th, ar, ap = normal(rng, k, b), normal(rng, k, b), normal(rng, k, b)
    c = data.draw(masks(b))
    w = normal(rng, b)  # random cotangent
    g_th, g_ar, g_ap = _grad_weighted_rel_adv(th, ar, ap, c, w)
    exactly_zero(g_ar)
    exactly_zero(g_ap)
    # The gradient reaches A_theta only through each column's minimising critic.
    gaps = th.astype(np.float64) - ref_baseline(ar, ap, c)
    onehot = np.zeros((k, b))
    onehot[np.argmin(gaps, axis=0), np.arange(b)] = 1.0
    close(g_th, onehot * w[None], atol=1e-6)


@SETTINGS
@given(seeds, bs, f32(0.0, 1.0), f32(0.05, 5.0), st.data())
def test_relative_loss_matches_reference(seed, b, margin, kappa, data):
    rng = np.random.default_rng(seed)
    delta = normal(rng, b, scale=2.0)
    m = data.draw(masks(b))
    close(J.relative_loss(delta, margin, kappa, m), ref_relative_loss(delta, margin, kappa, m))
    g = np.asarray(jgrad("relative_loss")(delta, margin, kappa, m))
    sig = 1.0 / (1.0 + np.exp(-(margin - delta.astype(np.float64)) / kappa))
    close(g, -sig * m / max(m.sum(), 1.0), atol=1e-6)
    # A larger advantage never raises the loss, and strictly lowers it unless the
    # softplus slope has underflowed far past the margin.
    assert np.all(g <= 0)
    live = (m > 0) & ((margin - delta.astype(np.float64)) / kappa > -30)
    assert np.all(g[live] < 0)
    exactly_zero(g[m == 0])


@SETTINGS
@given(seeds, ks, bs, st.data())
def test_advantage_spread_is_the_masked_std_over_critics_and_batch(seed, k, b, data):
    rng = np.random.default_rng(seed)
    adv = normal(rng, k, b, scale=0.3)
    m = data.draw(masks(b))
    assume(m.sum() > 0)
    sel = adv[:, m > 0].astype(np.float64)
    close(L.advantage_spread(jnp.asarray(adv), jnp.asarray(m)), max(sel.std(), 1e-6), rtol=1e-4, atol=1e-6)
    # Masked-out columns do not count, whatever their values.
    wild = np.where(m[None] > 0, adv, 1e3).astype(np.float32)
    close(L.advantage_spread(jnp.asarray(wild), jnp.asarray(m)), max(sel.std(), 1e-6), rtol=1e-4, atol=1e-6)
    # A constant critic has no spread: the floor keeps the scale positive.
    close(L.advantage_spread(jnp.full((k, b), 0.7), jnp.asarray(m)), 1e-6, rtol=1e-3)


@SETTINGS
@given(seeds, bs, f32(0.001, 10.0), st.data())
def test_relative_loss_in_units_of_the_spread_is_scale_free(seed, b, s, data):
    """The learner's rel_scale="advantage_spread" reads Eq. 12 as s * L(Delta / s): advantages and
    their spread scaled together by any factor scale the loss by that factor, and the slope in
    Delta not at all (the hinge saturates at the same relative improvement)."""
    rng = np.random.default_rng(seed)
    delta = normal(rng, b, scale=0.2)
    m = data.draw(masks(b))

    def f(d, sc):
        return sc * L.relative_loss(d / sc, 0.05, 0.05, jnp.asarray(m))

    close(f(jnp.asarray(delta * s), s), s * float(f(jnp.asarray(delta), 1.0)), rtol=1e-4, atol=1e-7)
    g1 = np.asarray(jax.grad(f)(jnp.asarray(delta), 1.0))
    gs = np.asarray(jax.grad(f)(jnp.asarray(delta * s), s))
    close(gs, g1, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("kappa", [0.0, -1.0])
def test_relative_loss_rejects_nonpositive_kappa(kappa):
    with pytest.raises(ValueError, match="kappa"):
        J.relative_loss(jnp.zeros(3), 0.1, kappa, jnp.ones(3))


# --------------------------------------------------------------------------- behaviour cloning / reference


@SETTINGS
@given(st.data(), bs)
def test_behavior_mask_is_max_of_success_and_correction(data, b):
    s, c = data.draw(masks(b)), data.draw(masks(b))
    chi = np.asarray(J.behavior_mask(s, c))
    assert chi.dtype == np.float32
    np.testing.assert_array_equal(chi, np.maximum(s, c))
    np.testing.assert_array_equal(J.behavior_mask(s.astype(bool), c.astype(bool)), np.maximum(s, c))


def test_behavior_mask_truth_table():
    s = np.array([0, 0, 1, 1], np.float32)
    c = np.array([0, 1, 0, 1], np.float32)
    np.testing.assert_array_equal(J.behavior_mask(s, c), [0, 1, 1, 1])


@SETTINGS
@given(seeds, bs, hs, ds, st.data())
def test_flow_matching_bc_loss_matches_reference_and_gradients(seed, b, h, d, data):
    rng = np.random.default_rng(seed)
    v, n, a = normal(rng, b, h, d), normal(rng, b, h, d), normal(rng, b, h, d)
    m = data.draw(masks(b))
    close(J.flow_matching_bc_loss(v, n, a, m), ref_flow_bc(v, n, a, m))
    gv, gn, ga = jgrad("flow_matching_bc_loss", (0, 1, 2))(v, n, a, m)
    exactly_zero(gn)  # the flow target u = noise - actions is a constant
    exactly_zero(ga)
    expect = 2.0 * (v.astype(np.float64) - (n - a)) * m[:, None, None] / (h * d * max(m.sum(), 1.0))
    close(gv, expect, atol=1e-6)
    if m.sum() > 0:
        assert np.abs(np.asarray(gv)).max() > 0
    # Perfect velocity prediction -> zero loss.
    exactly_zero(J.flow_matching_bc_loss(n - a, n, a, m))


@SETTINGS
@given(seeds, bs, hs, ds, st.data())
def test_reference_loss_matches_reference_and_gradients(seed, b, h, d, data):
    rng = np.random.default_rng(seed)
    at, ar = normal(rng, b, h, d), normal(rng, b, h, d)
    body = data.draw(st.lists(st.booleans(), min_size=d, max_size=d)).copy()
    body = np.asarray(body, bool)
    close(J.reference_loss(at, ar, body), ref_reference_loss(at, ar, body))
    g_t, g_r = jgrad("reference_loss", (0, 1))(at, ar, body)
    exactly_zero(g_r)  # the frozen reference is a constant
    d_b = max(int(body.sum()), 1)
    expect = 2.0 * (at.astype(np.float64) - ar) * body[None, None, :] / (b * h * d_b)
    close(g_t, expect, atol=1e-6)
    exactly_zero(np.asarray(g_t)[..., ~body])  # non-body dims are not regularised
    if body.any():
        assert np.abs(np.asarray(g_t)).max() > 0
    # Differences only on non-body dims cost nothing.
    at2 = np.where(body[None, None, :], ar, at).astype(np.float32)
    exactly_zero(J.reference_loss(at2, ar, body))


@SETTINGS
@given(f32(0, 10), f32(-10, 10), f32(0, 10), st.tuples(f32(0, 1), f32(0, 1), f32(0, 1)))
def test_actor_loss_weights(bc, rel, ref, w):
    args = (jnp.float32(bc), jnp.float32(rel), jnp.float32(ref))
    close(L.actor_loss(*args, w), w[0] * bc + w[1] * rel + w[2] * ref, atol=1e-4)
    close(L.actor_loss(*args), 0.25 * bc + 0.5 * rel + 0.25 * ref, atol=1e-4)
    grads = jax.grad(L.actor_loss, argnums=(0, 1, 2))(*args, w)
    close(np.array(grads), np.array(w, np.float64), atol=1e-7)


@pytest.mark.parametrize("weights", [(0.5, 0.5), (0.2, 0.3, 0.4, 0.1), (0.5, -0.1, 0.6)])
def test_actor_loss_rejects_bad_weights(weights):
    with pytest.raises(ValueError, match="weights"):
        L.actor_loss(jnp.float32(1), jnp.float32(1), jnp.float32(1), weights)


# --------------------------------------------------------------------------- batch permutation


@SETTINGS
@given(seeds, ks, bs, hs, ds, st.integers(1, 4), st.data())
def test_batch_permutation_invariance(seed, k, b, h, d, dc, data):
    rng = np.random.default_rng(seed)
    rl, intervened, success, done = (data.draw(masks(b)) for _ in range(4))
    batch = dict(
        rewards=normal(rng, b, h),
        done=done,
        q_next=normal(rng, k, b),
        q=normal(rng, k, b, scale=3.0),
        rl=rl,
        a_exec=normal(rng, b, dc),
        a_prop=normal(rng, b, dc),
        intervened=intervened,
        adv_exec=normal(rng, k, b),
        adv_prop=normal(rng, k, b),
        adv_theta=normal(rng, k, b),
        adv_ref=normal(rng, k, b),
        success=success,
        v=normal(rng, b, h, d),
        noise=normal(rng, b, h, d),
        actions=normal(rng, b, h, d),
        a_theta=normal(rng, b, h, d),
        a_ref=normal(rng, b, h, d),
    )
    # Batch axis: 1 for [K, B] arrays, 0 otherwise.
    kb = {"q_next", "q", "adv_exec", "adv_prop", "adv_theta", "adv_ref"}
    body = np.asarray(data.draw(st.lists(st.booleans(), min_size=d, max_size=d)), bool)

    def run(x):
        y = J.td_target(x["rewards"], x["done"], x["q_next"], 0.9)
        c = J.correction_flags(x["a_exec"], x["a_prop"], x["intervened"], 0.5)
        delta = J.relative_advantage(x["adv_theta"], x["adv_ref"], x["adv_prop"], c)
        chi = J.behavior_mask(x["success"], c)
        td = J.td_loss(x["q"], y, x["rl"])
        rank = J.rank_loss(x["adv_exec"], x["adv_prop"], c, 0.3)
        rel = J.relative_loss(delta, 0.1, 0.5, x["rl"])
        bc = J.flow_matching_bc_loss(x["v"], x["noise"], x["actions"], chi)
        ref = J.reference_loss(x["a_theta"], x["a_ref"], body)
        per_sample = dict(y=y, c=c, delta=delta, chi=chi)
        scalars = dict(
            td=td,
            rank=rank,
            critic=L.critic_loss(td, rank),
            rel=rel,
            bc=bc,
            ref=ref,
            actor=L.actor_loss(bc, rel, ref),
            mm=J.masked_mean(y, x["rl"]),
        )
        return {k_: np.asarray(v_) for k_, v_ in per_sample.items()}, {k_: float(v_) for k_, v_ in scalars.items()}

    perm = rng.permutation(b)
    permuted = {name: (arr[:, perm] if name in kb else arr[perm]) for name, arr in batch.items()}
    ps, sc = run(batch)
    ps_p, sc_p = run(permuted)
    for name in ps:
        np.testing.assert_allclose(ps_p[name], ps[name][perm], rtol=1e-6, atol=1e-6, err_msg=name)
    for name in sc:
        np.testing.assert_allclose(sc_p[name], sc[name], rtol=1e-5, atol=1e-5, err_msg=name)


# --------------------------------------------------------------------------- shape errors


def _z(*s):
    return jnp.zeros(s, jnp.float32)


SHAPE_ERRORS = [
    ("x", lambda: L.masked_mean(_z(3, 2), _z(3))),
    ("mask", lambda: L.masked_mean(_z(3), _z(4))),
    ("rewards", lambda: L.td_target(_z(3), _z(3), _z(2, 3), 0.9)),
    ("done", lambda: L.td_target(_z(3, 2), _z(4), _z(2, 3), 0.9)),
    ("q_next_target", lambda: L.td_target(_z(3, 2), _z(3), _z(2, 4), 0.9)),
    ("q_next_target", lambda: L.td_target(_z(3, 2), _z(3), _z(3), 0.9)),
    ("y", lambda: L.td_loss(_z(2, 3), _z(2), _z(3))),
    ("mask", lambda: L.td_loss(_z(2, 3), _z(3), _z(2))),
    ("a_prop", lambda: L.correction_flags(_z(3, 2), _z(3, 3), _z(3), 0.1)),
    ("intervened", lambda: L.correction_flags(_z(3, 2), _z(3, 2), _z(2), 0.1)),
    ("adv_prop", lambda: L.rank_loss(_z(2, 3), _z(3, 2), _z(3), 0.1)),
    ("c", lambda: L.rank_loss(_z(2, 3), _z(2, 3), _z(2), 0.1)),
    ("td", lambda: L.critic_loss(_z(3), _z())),
    ("rank", lambda: L.critic_loss(_z(), _z(1))),
    ("adv_theta", lambda: L.relative_advantage(_z(3), _z(3), _z(3), _z(3))),
    ("adv_ref", lambda: L.relative_advantage(_z(2, 3), _z(2, 4), _z(2, 3), _z(3))),
    ("c", lambda: L.relative_advantage(_z(2, 3), _z(2, 3), _z(2, 3), _z(2))),
    ("delta_adv", lambda: L.relative_loss(_z(2, 3), 0.1, 0.5, _z(3))),
    ("c", lambda: L.behavior_mask(_z(3), _z(2))),
    ("noise", lambda: L.flow_matching_bc_loss(_z(2, 3, 4), _z(2, 3, 3), _z(2, 3, 4), _z(2))),
    ("actions", lambda: L.flow_matching_bc_loss(_z(2, 3, 4), _z(2, 3, 4), _z(2, 4, 4), _z(2))),
    ("mask", lambda: L.flow_matching_bc_loss(_z(2, 3, 4), _z(2, 3, 4), _z(2, 3, 4), _z(3))),
    ("a_ref", lambda: L.reference_loss(_z(2, 3, 4), _z(2, 3), jnp.ones(4, bool))),
    ("body_dims", lambda: L.reference_loss(_z(2, 3, 4), _z(2, 3, 4), jnp.ones(3, bool))),
]


@pytest.mark.parametrize("name,call", SHAPE_ERRORS, ids=[f"{i}-{n}" for i, (n, _) in enumerate(SHAPE_ERRORS)])
def test_shape_errors_name_the_argument(name, call):
    with pytest.raises(ValueError, match=rf"^{name} must have"):
        call()
