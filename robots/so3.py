"""SO(3) exponential and logarithm that work on numpy and jax arrays alike.

Every function takes ``(..., 3)`` vectors or ``(..., 3, 3)`` matrices and picks
its array namespace from its inputs (``namespace``), so the same code runs in
an MJX physics substep under jit and on a real robot's numpy control loop.
Branches are selected with ``where`` (both sides computed on safe inputs), so
they trace under jit and stay NaN-free in numpy.
"""

from __future__ import annotations

import numpy as np

try:
    import jax
    import jax.numpy as jnp
except ImportError:  # the numpy path must not need jax (real-robot hosts)
    jax = jnp = None


def namespace(*xs):
    """jax.numpy if any argument is a jax array or tracer, else numpy."""
    if jax is not None and any(isinstance(x, jax.Array) for x in xs):
        return jnp
    return np


def hat(w):
    """(..., 3) -> (..., 3, 3) skew matrix with hat(w) @ x = w x x."""
    xp = namespace(w)
    w = xp.asarray(w)
    z = xp.zeros_like(w[..., 0])
    return xp.stack(
        [
            xp.stack([z, -w[..., 2], w[..., 1]], -1),
            xp.stack([w[..., 2], z, -w[..., 0]], -1),
            xp.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def vee(W):
    """Inverse of hat, taken from the antisymmetric part (robust to a symmetric error)."""
    return 0.5 * namespace(W).stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1
    )


def exp(w):
    """Rotation vector -> matrix, Rodrigues: R = I + A hat(w) + B hat(w)^2 (Taylor series near 0)."""
    xp = namespace(w)
    w = xp.asarray(w)
    t2 = xp.sum(w * w, -1)[..., None, None]
    small = t2 < 1e-8
    t2s = xp.where(small, 1.0, t2)
    t = xp.sqrt(t2s)
    A = xp.where(small, 1.0 - t2 / 6.0, xp.sin(t) / t)
    B = xp.where(small, 0.5 - t2 / 24.0, (1.0 - xp.cos(t)) / t2s)
    W = hat(w)
    return xp.eye(3) + A * W + B * (W @ W)


def log(R):
    """Matrix -> rotation vector in the ball |w| <= pi: Log(R)^vee.

    The angle is atan2(|s|, c) with s = vee(R - R^T)/2 = sin(theta) a and
    c = (tr R - 1)/2, accurate over the whole range (arccos is not, near 0 and
    pi). Below 2pi/3 the result is s * theta / sin(theta) (series near 0);
    above, sin(theta) is small and the axis is read from the symmetric part
    (R + R^T)/2 - c I = (1 - c) a a^T instead, using its largest column and
    the sign that agrees with s.
    """
    xp = namespace(R)
    R = xp.asarray(R)
    c = xp.clip(0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0), -1.0, 1.0)
    s = vee(R)
    ss = xp.sum(s * s, -1)
    # sqrt is only taken of values kept away from 0, so gradients stay finite at R = I.
    tiny = ss < 1e-30
    sn = xp.where(tiny, 0.0, xp.sqrt(xp.where(tiny, 1.0, ss)))
    theta = xp.arctan2(sn, c)
    ratio = xp.where(tiny, 1.0 + ss / 6.0, theta / xp.where(tiny, 1.0, sn))
    near_0_branch = s * ratio[..., None]

    B = 0.5 * (R + xp.swapaxes(R, -1, -2)) - c[..., None, None] * xp.eye(3)
    diag = xp.stack([B[..., 0, 0], B[..., 1, 1], B[..., 2, 2]], -1)
    onehot = (xp.arange(3) == xp.argmax(diag, -1)[..., None]).astype(R.dtype)
    col = xp.einsum("...ij,...j->...i", B, onehot)
    cc = xp.sum(col * col, -1)
    axis = col / xp.sqrt(xp.where(cc > 1e-12, cc, 1.0))[..., None]
    sign = xp.where(xp.sum(axis * s, -1) < 0, -1.0, 1.0)
    near_pi_branch = axis * (sign * theta)[..., None]
    return xp.where((c < -0.5)[..., None], near_pi_branch, near_0_branch)
