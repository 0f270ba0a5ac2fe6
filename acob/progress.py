"""A process reward model from one demonstration (the robo_dopamine baseline, experiments/methods.py).

Progress p(o) in [0, 1] is regressed on the frozen prefix features ``feat`` (what the critics
read, ``acob.policy.encode``) of one demonstration's decision steps, labelled t / (T - 1):

    p(o) = sigmoid(w2 . tanh(W1 (feat - mu) / sigma + b1) + b2)
    L    = mean_t (p(o_t) - t / (T - 1))^2                     (Adam, full batch)

and the dense reward of a transition is the change in predicted progress,

    r_t = p(o_{t+1}) - p(o_t),

credited to the transition's last executed control period (the chunk's return is its sum).
Parameters are a flat map of arrays (saved as .npz, nothing pickled), frozen during Stage II.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from acob.atomic import atomic_open

__all__ = ["init", "predict", "fit", "reward_fn", "save", "load"]

KEYS = ("mu", "sigma", "w1", "b1", "w2", "b2")


def init(key, feat_dim: int, hidden: int = 64) -> dict:
    k1, k2 = jax.random.split(key)
    return {
        "mu": jnp.zeros(feat_dim),
        "sigma": jnp.ones(feat_dim),
        "w1": jax.random.normal(k1, (feat_dim, hidden)) / np.sqrt(feat_dim),
        "b1": jnp.zeros(hidden),
        "w2": jax.random.normal(k2, (hidden,)) / np.sqrt(hidden),
        "b2": jnp.zeros(()),
    }


def predict(params: dict, feat: Float[Array, "B F"]) -> Float[Array, " B"]:
    """p(o) in [0, 1] for features [B, F]."""
    assert feat.ndim == 2 and feat.shape[1] == params["mu"].shape[0], (feat.shape, params["mu"].shape)
    x = (feat - params["mu"]) / params["sigma"]
    return jax.nn.sigmoid(jnp.tanh(x @ params["w1"] + params["b1"]) @ params["w2"] + params["b2"])


def fit(feat: Float[Array, "T F"], *, steps: int = 500, lr: float = 1e-2, key=None, hidden: int = 64) -> tuple:
    """Fits p to one demonstration's features [T, F] (its decision steps in order); returns
    (params, final mean squared error)."""
    feat = jnp.asarray(feat, jnp.float32)
    T = feat.shape[0]
    if T < 2:
        raise ValueError(f"a progress model needs a demonstration of at least 2 decisions, got {T}")
    if not bool(jnp.isfinite(feat).all()):
        raise ValueError("the demonstration's features are not finite")
    params = init(jax.random.key(0) if key is None else key, feat.shape[1], hidden)
    params["mu"] = feat.mean(0)
    params["sigma"] = jnp.maximum(feat.std(0), 1e-3)
    target = jnp.arange(T, dtype=jnp.float32) / (T - 1)
    trainable = {k: params[k] for k in ("w1", "b1", "w2", "b2")}
    opt = optax.adam(lr)

    def loss(tr):
        return jnp.mean((predict({**params, **tr}, feat) - target) ** 2)

    @jax.jit
    def run(tr):
        def step(carry, _):
            tr, s = carry
            v, g = jax.value_and_grad(loss)(tr)
            u, s = opt.update(g, s, tr)
            return (optax.apply_updates(tr, u), s), v

        (tr, _), _ = jax.lax.scan(step, (tr, opt.init(tr)), None, length=steps)
        return tr, loss(tr)

    trainable, mse = run(trainable)
    return {**params, **trainable}, float(mse)


def reward_fn(params: dict):
    """``batch -> rewards [B, H_e]``: the change in predicted progress from ``batch.feat`` to
    ``batch.feat_next``, in the last executed period (a pure function; ``params`` are constants)."""
    params = {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}

    def rewards(batch) -> Float[Array, "B He"]:
        dp = predict(params, batch.feat_next) - predict(params, batch.feat)
        return jnp.zeros_like(batch.rewards).at[:, -1].set(dp)

    return rewards


def save(path: str, params: dict) -> None:
    with atomic_open(path, "wb") as f:
        np.savez(f, **{k: np.asarray(params[k]) for k in KEYS})


def load(path: str) -> dict:
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in KEYS if k not in z.files]
        if missing:
            raise ValueError(f"{path} is not a progress model (missing {missing})")
        params = {k: np.asarray(z[k], np.float32) for k in KEYS}
    if not all(np.isfinite(v).all() for v in params.values()):
        raise ValueError(f"{path} holds non-finite parameters")
    return params
