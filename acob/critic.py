"""Critic ensemble Q_k(omega, a_hat) = V_k(omega) + A_k(omega, a_hat) (Section III-B).

omega = (frozen visual or privileged features, proprioception); a_hat is the
critic action representation vec(P_c a_{0:H}), with P_c dropping inactive
action dims. The K critics' weights are stacked on a leading axis, so one
einsum evaluates the whole ensemble.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct
from jaxtyping import Array, Float

from acob.config import ModelConfig
from acob.layers import layer_norm
from acob.losses import correction_flags
from acob.types import padded_rows

__all__ = [
    "CriticEnsemble",
    "CriticOutput",
    "StackedMLP",
    "clip_chunk",
    "critic_action_repr",
    "correction_flags_of",
    "polyak",
]


def clip_chunk(actions):
    """A model-space chunk clipped to [-1, 1], the range the policy's actions map into the env
    (``stream.task_io.TaskIO.to_env`` clips the same way): what the robot would execute."""
    return jnp.clip(actions, -1.0, 1.0)


def critic_action_repr(actions: Float[Array, "B H D"], dims, steps: int | None = None) -> Float[Array, "B HDc"]:
    """a_hat = vec(P_c clip(a)_{0:H}): keep the first ``steps`` steps (the executed part; None: all)
    and the active dims ``dims``, flattened over the chunk. Every chunk the critic scores comes
    through here, data (a_exec, a_prop) and queries (a_theta, a_ref, bootstrap and Cal-QL actions)
    alike, so each is clipped to what it would execute (``clip_chunk``): a query past the range
    is scored as the clipped action the robot would run, not extrapolated."""
    if actions.ndim != 3:
        raise ValueError(f"actions must be [B, H, D], got {actions.shape}")
    idx = np.asarray(dims, dtype=np.int32)
    return clip_chunk(actions)[:, :steps, idx].reshape(actions.shape[0], -1)


def correction_flags_of(a_exec, a_prop, intervened, *, dims, steps: int | None, eps: float) -> np.ndarray:
    """c_t of chunks [B, H, D] (Section III-B) on the critic representation P_c (the first
    ``steps`` steps, dims ``dims``: ModelConfig.critic_steps() / critic_dims()): the one place c_t
    is computed. The stream calls it once per committed episode and stores the flags; the
    learner reads the stored flags."""

    # Rows padded to at least 64 and a power of two (zeros, cut off after): an episode's length
    # would otherwise be a new shape for each of the few operations below, each compiled again for
    # every new length (on a GPU about 0.1 s each). Episodes up to 64 decisions share one shape.
    n = len(intervened)
    size = padded_rows(n)

    def pad(a):
        a = np.asarray(a, np.float32)
        return np.concatenate([a, np.zeros((size - n,) + a.shape[1:], np.float32)])

    def rep(a):
        return critic_action_repr(jnp.asarray(pad(a)), dims, steps)

    return np.asarray(correction_flags(rep(a_exec), rep(a_prop), jnp.asarray(pad(intervened)), eps))[:n]


@struct.dataclass
class CriticOutput:
    q: Float[Array, "K B"]
    v: Float[Array, "K B"]
    adv: Float[Array, "K B"]


class StackedMLP(nnx.Module):
    """K independent MLPs (Dense -> LayerNorm -> act)* -> Dense(1), weights [K, ...]; ``act``
    SiLU for ACoB's critics, tanh for HIL-SERL's (acob.sac)."""

    def __init__(self, k, d_in, hidden, depth, *, rngs: nnx.Rngs, out_scale=1e-2, act=jax.nn.silu):
        self.act = act
        dims = [d_in] + [hidden] * depth
        self.ws = nnx.List(
            [nnx.Param(jax.random.normal(rngs.params(), (k, a, b)) / math.sqrt(a)) for a, b in zip(dims[:-1], dims[1:])]
        )
        self.bs = nnx.List([nnx.Param(jnp.zeros((k, b))) for b in dims[1:]])
        self.ln_s = nnx.List([nnx.Param(jnp.ones((k, b))) for b in dims[1:]])
        self.ln_b = nnx.List([nnx.Param(jnp.zeros((k, b))) for b in dims[1:]])
        # A small last layer keeps initial values near zero, so early TD targets are tame.
        self.w_out = nnx.Param(out_scale * jax.random.normal(rngs.params(), (k, hidden, 1)) / math.sqrt(hidden))
        self.b_out = nnx.Param(jnp.zeros((k, 1)))

    def __call__(self, x):  # x: [K, B, d_in] or [B, d_in]
        h = x if x.ndim == 3 else jnp.broadcast_to(x, (self.w_out.value.shape[0],) + x.shape)
        for w, b, s, o in zip(self.ws, self.bs, self.ln_s, self.ln_b):
            h = jnp.einsum("kbi,kio->kbo", h, w.value) + b.value[:, None]
            h = self.act(layer_norm(h, s.value[:, None], o.value[:, None]))
        return (jnp.einsum("kbi,kio->kbo", h, self.w_out.value) + self.b_out.value[:, None])[..., 0]


class CriticEnsemble(nnx.Module):
    def __init__(self, cfg: ModelConfig, feature_dim: int, *, rngs: nnx.Rngs):
        self.cfg = cfg
        k = cfg.num_critics
        self.feature_dim = feature_dim
        self.action_repr_dim = cfg.critic_steps() * len(cfg.critic_dims())
        # Each critic projects the (possibly wide) frozen features to a small width first.
        self.feat_w = nnx.Param(
            jax.random.normal(rngs.params(), (k, feature_dim, cfg.critic_feature_dim)) / math.sqrt(feature_dim)
        )
        self.feat_ln_s = nnx.Param(jnp.ones((k, cfg.critic_feature_dim)))
        self.feat_ln_b = nnx.Param(jnp.zeros((k, cfg.critic_feature_dim)))
        omega_dim = cfg.critic_feature_dim + cfg.state_dim
        self.value = StackedMLP(k, omega_dim, cfg.critic_hidden, cfg.critic_depth, rngs=rngs)
        self.advantage = StackedMLP(k, omega_dim + self.action_repr_dim, cfg.critic_hidden, cfg.critic_depth, rngs=rngs)

    def omega(self, features, state):
        if features.shape[-1] != self.feature_dim:
            raise ValueError(f"critic features have {features.shape[-1]} dims, expected {self.feature_dim}")
        if state.shape[-1] != self.cfg.state_dim:
            raise ValueError(f"critic state has {state.shape[-1]} dims, expected {self.cfg.state_dim}")
        f = jnp.einsum("bi,kio->kbo", features.astype(jnp.float32), self.feat_w.value)
        f = jnp.tanh(layer_norm(f, self.feat_ln_s.value[:, None], self.feat_ln_b.value[:, None]))
        s = jnp.broadcast_to(state.astype(jnp.float32), (f.shape[0],) + state.shape)
        return jnp.concatenate([f, s], axis=-1)  # [K, B, omega]

    def value_fn(self, omega):
        return self.value(omega)

    def advantage_fn(self, omega, a_hat):
        if a_hat.shape[-1] != self.action_repr_dim:
            raise ValueError(f"a_hat has {a_hat.shape[-1]} dims, expected {self.action_repr_dim}")
        a = jnp.broadcast_to(a_hat.astype(jnp.float32), (omega.shape[0],) + a_hat.shape)
        return self.advantage(jnp.concatenate([omega, a], axis=-1))

    def __call__(self, features, state, a_hat) -> CriticOutput:
        om = self.omega(features, state)
        v = self.value_fn(om)
        adv = self.advantage_fn(om, a_hat)
        return CriticOutput(q=v + adv, v=v, adv=adv)


def polyak(target, online, tau: float):
    """phi_bar <- (1 - tau) phi_bar + tau phi."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)
