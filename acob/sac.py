"""HIL-SERL's learner (Luo et al. 2024): a compact policy trained in full with SAC.

What it trains, from HIL-SERL's code (serl_launcher): a tanh-squashed Gaussian actor (MLP
[256, 256] with LayerNorm and tanh, std clipped to [1e-5, 5]); an ensemble of two critics of
the same shape with the minimum of both in the TD target and no entropy term in it; the
temperature tuned automatically from 1e-2 towards an entropy of -A/2; Adam at 3e-4 for all
three; Polyak targets at tau = 0.005; two critic updates per actor update (its CTA ratio).
The observation encoder is shared: the critic loss trains it and the actor reads it through
a stop-gradient. From the privileged vector it is the identity on (state, privileged); from
cameras a small CNN per camera (shared weights) with a 256-wide bottleneck, trained from
scratch (HIL-SERL uses a frozen ImageNet ResNet-10, which simulation renders do not match).

Actions are single control steps in the model's [-1, 1] space (stream.task_io.TaskIO's
step-wise map), which the tanh head covers exactly. The update function is
``state, batches, rng -> state, metrics`` over an ``acob.types.StepBatch`` holding one batch per
critic update (a leading axis of ``critic_updates``): SERL's learner draws a fresh batch for each
update, the joint actor-critic update included. It is jitted with the state donated, as
acob.learner's are.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct

from acob import losses
from acob.critic import StackedMLP, polyak
from acob.layers import layer_norm
from acob.types import Observation, StepBatch

__all__ = ["SACConfig", "SACGraphs", "SACState", "SACLearner", "init_sac", "make_sac_learner"]


@dataclasses.dataclass(frozen=True)
class SACConfig:
    hidden: int = 256
    depth: int = 2
    num_critics: int = 2
    gamma: float = 0.97
    lr: float = 3e-4  # actor, critic and temperature
    tau: float = 0.005
    temperature_init: float = 1e-2
    target_entropy: float | None = None  # None: -action_dim / 2
    std_min: float = 1e-5
    std_max: float = 5.0
    critic_updates: int = 2  # critic updates per actor update (HIL-SERL's cta_ratio)
    batch: int = 256  # half from the demonstration buffer, half from replay
    cnn_channels: tuple[int, ...] = (32, 64, 128)
    bottleneck: int = 256

    def __post_init__(self):
        if self.critic_updates < 1 or self.num_critics < 2 or self.batch < 2 or self.batch % 2:
            raise ValueError(
                f"SACConfig needs critic_updates >= 1, num_critics >= 2 and an even batch >= 2, got "
                f"{self.critic_updates}, {self.num_critics}, {self.batch}"
            )
        if not (0 < self.gamma <= 1 and 0 < self.tau <= 1 and self.temperature_init > 0 and self.lr > 0):
            raise ValueError(f"SACConfig: gamma, tau in (0, 1], temperature_init and lr > 0 (got {self})")


class Encoder(nnx.Module):
    """Observation -> features: (state, privileged), or per-camera CNN bottlenecks and the state."""

    def __init__(self, cfg: SACConfig, example: Observation, *, rngs: nnx.Rngs):
        self.use_images = example.uses_images
        s = example.state.shape[-1]
        if not self.use_images:
            self.dim = s + example.privileged.shape[-1]
            return
        c_in, convs = 3, []
        for c in cfg.cnn_channels:
            convs.append(nnx.Conv(c_in, c, (3, 3), strides=(2, 2), rngs=rngs))
            c_in = c
        self.convs = nnx.List(convs)
        side = example.images.shape[2]
        for _ in cfg.cnn_channels:
            side = -(-side // 2)
        self.proj = nnx.Linear(side * side * c_in, cfg.bottleneck, rngs=rngs)
        self.ln_s = nnx.Param(jnp.ones((cfg.bottleneck,)))
        self.ln_b = nnx.Param(jnp.zeros((cfg.bottleneck,)))
        self.dim = example.images.shape[1] * cfg.bottleneck + s

    def __call__(self, obs: Observation):
        if not self.use_images:
            return jnp.concatenate([obs.state, obs.privileged], axis=-1).astype(jnp.float32)
        b, c = obs.images.shape[:2]
        x = obs.images.reshape((b * c,) + obs.images.shape[2:]).astype(jnp.float32)
        for conv in self.convs:
            x = jax.nn.relu(conv(x))
        x = jnp.tanh(layer_norm(self.proj(x.reshape(b * c, -1)), self.ln_s.value, self.ln_b.value))
        x = x.reshape(b, c, -1) * obs.image_mask[..., None]  # a camera the robot lacks reads zeros
        return jnp.concatenate([x.reshape(b, -1), obs.state.astype(jnp.float32)], axis=-1)


class Actor(nnx.Module):
    """Tanh-Gaussian head: features -> (mean, log_std) of the pre-tanh action."""

    def __init__(self, cfg: SACConfig, d_in: int, action_dim: int, *, rngs: nnx.Rngs):
        self.cfg, self.action_dim = cfg, action_dim
        dims = [d_in] + [cfg.hidden] * cfg.depth
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
        self.norms = nnx.List([nnx.LayerNorm(b, rngs=rngs) for b in dims[1:]])
        self.out = nnx.Linear(cfg.hidden, 2 * action_dim, rngs=rngs)

    def __call__(self, feat):
        h = feat
        for lin, norm in zip(self.layers, self.norms):
            h = jnp.tanh(norm(lin(h)))
        mean, log_std = jnp.split(self.out(h), 2, axis=-1)
        return mean, jnp.clip(log_std, math.log(self.cfg.std_min), math.log(self.cfg.std_max))


class Critics(nnx.Module):
    def __init__(self, cfg: SACConfig, d_in: int, action_dim: int, *, rngs: nnx.Rngs):
        self.mlp = StackedMLP(
            cfg.num_critics, d_in + action_dim, cfg.hidden, cfg.depth, rngs=rngs, out_scale=1.0, act=jnp.tanh
        )

    def __call__(self, feat, action):  # -> [K, B]
        return self.mlp(jnp.concatenate([feat, action.astype(jnp.float32)], axis=-1))


@dataclasses.dataclass(frozen=True)
class SACGraphs:
    cfg: SACConfig
    action_dim: int
    encoder: object
    actor: object
    critics: object


@struct.dataclass
class SACState:
    step: jax.Array
    encoder: nnx.State
    actor: nnx.State
    critics: nnx.State
    target_encoder: nnx.State
    target_critics: nnx.State
    log_alpha: jax.Array
    critic_opt: object  # over (encoder, critics)
    actor_opt: object
    alpha_opt: object


def init_sac(cfg: SACConfig, example: Observation, action_dim: int, rng) -> tuple[SACGraphs, SACState]:
    rngs = nnx.Rngs(rng)
    enc = Encoder(cfg, example, rngs=rngs)
    actor, critics = Actor(cfg, enc.dim, action_dim, rngs=rngs), Critics(cfg, enc.dim, action_dim, rngs=rngs)
    (ge, pe), (ga, pa), (gc, pc) = nnx.split(enc), nnx.split(actor), nnx.split(critics)
    opt = optax.adam(cfg.lr)
    log_alpha = jnp.asarray(math.log(cfg.temperature_init), jnp.float32)

    # own buffers: the update donates the state
    def copy(t):
        return jax.tree.map(jnp.copy, t)

    state = SACState(
        step=jnp.zeros((), jnp.int32),
        encoder=pe,
        actor=pa,
        critics=pc,
        target_encoder=copy(pe),
        target_critics=copy(pc),
        log_alpha=log_alpha,
        critic_opt=opt.init((pe, pc)),
        actor_opt=opt.init(pa),
        alpha_opt=opt.init(log_alpha),
    )
    return SACGraphs(cfg, action_dim, ge, ga, gc), state


@dataclasses.dataclass(frozen=True)
class SACLearner:
    cta_cycle: Callable  # (state, StepBatch, rng) -> (state, metrics)
    act: Callable  # (state, Observation, rng, deterministic) -> actions [B, A] in [-1, 1]


def make_sac_learner(g: SACGraphs, *, jit: bool = True) -> SACLearner:
    cfg = g.cfg
    opt = optax.adam(cfg.lr)
    target_entropy = -g.action_dim / 2.0 if cfg.target_entropy is None else cfg.target_entropy

    def enc(p):
        return nnx.merge(g.encoder, p)

    def actor(p):
        return nnx.merge(g.actor, p)

    def critics(p):
        return nnx.merge(g.critics, p)

    def sample(actor_params, feat, rng):
        mean, log_std = actor(actor_params)(feat)
        u = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
        return jnp.tanh(u), losses.tanh_gaussian_log_prob(mean, log_std, u)

    def critic_terms(params, state: SACState, batch: StepBatch, rng):
        enc_p, crit_p = params
        feat_next = jax.lax.stop_gradient(enc(state.encoder)(batch.next_obs))
        a_next, _ = sample(state.actor, feat_next, rng)
        q_next = critics(state.target_critics)(enc(state.target_encoder)(batch.next_obs), a_next)
        y = jax.lax.stop_gradient(batch.reward + cfg.gamma * (1.0 - batch.done) * jnp.min(q_next, axis=0))
        q = critics(crit_p)(enc(enc_p)(batch.obs), batch.action)
        td = losses.masked_mean(jnp.mean((q - y[None]) ** 2, axis=0), batch.mask)
        return td, {"td_loss": td, "q_mean": losses.masked_mean(jnp.mean(q, 0), batch.mask)}

    def critic_update(state: SACState, batch: StepBatch, rng):
        params = (state.encoder, state.critics)
        grads, m = jax.grad(critic_terms, has_aux=True)(params, state, batch, rng)
        upd, copt = opt.update(grads, state.critic_opt, params)
        enc_p, crit_p = optax.apply_updates(params, upd)
        return state.replace(
            encoder=enc_p,
            critics=crit_p,
            critic_opt=copt,
            target_encoder=polyak(state.target_encoder, enc_p, cfg.tau),
            target_critics=polyak(state.target_critics, crit_p, cfg.tau),
        ), m

    def actor_terms(actor_params, state: SACState, batch: StepBatch, rng):
        feat = jax.lax.stop_gradient(enc(state.encoder)(batch.obs))
        a, logp = sample(actor_params, feat, rng)
        q = critics(jax.lax.stop_gradient(state.critics))(feat, a)
        alpha = jnp.exp(state.log_alpha)
        # HIL-SERL's actor maximises the ensemble's mean (its target takes the minimum).
        loss = losses.sac_actor_loss(jnp.mean(q, axis=0, keepdims=True), logp, alpha, batch.mask)
        return loss, (logp, {"actor_loss": loss, "entropy": -losses.masked_mean(logp, batch.mask), "alpha": alpha})

    def actor_update(state: SACState, batch: StepBatch, rng):
        grads, (logp, m) = jax.grad(actor_terms, has_aux=True)(state.actor, state, batch, rng)
        upd, aopt = opt.update(grads, state.actor_opt, state.actor)
        t_grad = jax.grad(losses.sac_temperature_loss)(
            state.log_alpha, jax.lax.stop_gradient(logp), target_entropy, batch.mask
        )
        t_upd, topt = opt.update(t_grad, state.alpha_opt, state.log_alpha)
        return state.replace(
            actor=optax.apply_updates(state.actor, upd),
            actor_opt=aopt,
            log_alpha=optax.apply_updates(state.log_alpha, t_upd),
            alpha_opt=topt,
            step=state.step + 1,
        ), m

    def cta_cycle(state: SACState, batches: StepBatch, rng):
        """``critic_updates`` critic updates, update i on ``batches[i]``; the last is joint with the
        actor and temperature updates on the same batch (each from the state before it, as
        HIL-SERL's joint step)."""
        n = cfg.critic_updates
        if batches.action.ndim != 3 or batches.action.shape[0] != n:
            raise ValueError(
                f"cta_cycle needs one batch per critic update: a leading axis of critic_updates={n} "
                f"([{n}, B, A] actions), got actions of shape {batches.action.shape}"
            )
        batch = [jax.tree.map(lambda x, i=i: x[i], batches) for i in range(n)]
        keys = jax.random.split(rng, n + 1)
        for i in range(n - 1):
            state, _ = critic_update(state, batch[i], keys[i])
        with_actor, ma = actor_update(state, batch[-1], keys[-1])
        state, mc = critic_update(state, batch[-1], keys[-2])
        state = state.replace(
            actor=with_actor.actor,
            actor_opt=with_actor.actor_opt,
            log_alpha=with_actor.log_alpha,
            alpha_opt=with_actor.alpha_opt,
            step=with_actor.step,
        )
        return state, {**mc, **ma}

    def act(state: SACState, obs: Observation, rng, deterministic: bool = False):
        feat = enc(state.encoder)(obs)
        if deterministic:
            return jnp.tanh(actor(state.actor)(feat)[0])
        return sample(state.actor, feat, rng)[0]

    if jit:
        return SACLearner(
            cta_cycle=jax.jit(cta_cycle, donate_argnums=(0,)), act=jax.jit(act, static_argnames=("deterministic",))
        )
    return SACLearner(cta_cycle=cta_cycle, act=act)
