"""ACoB update functions ``state, batch, rng -> state, metrics`` (Eqs. 6-15, Algorithm 1).

``make_learner`` closes pure update functions over the static graphdefs and
configs and returns them jitted with the state buffer donated (``jit=False``
gives the same functions unjitted, for reference tests). Stage-II updates take an
``acob.types.Transition`` (the critic reads z_{t+1}, the actor z_t; both use the stored
correction flag c_t), Stage I an ``acob.types.ILBatch``.

In the no_kv_cache mode (state.prefix set) ``obs`` / ``obs_next`` replace the
contexts, and the learner recomputes them with the frozen prefix.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from acob import losses, policy
from acob.config import ACoBConfig
from acob.critic import critic_action_repr, polyak
from acob.sharding import committed
from acob.state import ACoBState, Graphs, ILState, il_optimizer, make_optimizer, merge_expert, merge_vla
from acob.types import ILBatch, Transition
from acob.vla import Context, sample_flow_time

__all__ = ["Learner", "make_learner"]


def _check_batch(batch, cls, where: str) -> None:
    if not isinstance(batch, cls):
        raise TypeError(f"the {where} update takes an acob.types.{cls.__name__}, got {type(batch).__name__}")


@dataclasses.dataclass(frozen=True)
class Learner:
    """The learner's update functions (each ``state, batch, rng -> state, metrics``)."""

    critic_update: Callable
    actor_update: Callable
    joint_update: Callable
    target_update: Callable
    cta_cycle: Callable
    critic_warmup: Callable
    il_step: Callable
    sample: Callable  # (lora, expert, ctx, noise) -> actions; the policy as the actor runs it


def _global_norm(tree):
    return optax.global_norm(tree)


def _commit_state(fn):
    """``fn(state, ...)`` with the state committed to a device first (acob.sharding.committed): a
    fresh or restored state would otherwise compile every update once more than a stepped one."""

    @functools.wraps(fn)
    def call(state, *args):
        return fn(committed(state), *args)

    call.lower = lambda state, *args: fn.lower(committed(state), *args)  # AOT (benchmarks' FLOP counts)
    return call


def make_learner(graphs: Graphs, acob: ACoBConfig, *, jit: bool = True, donate: bool = True, reward=None) -> Learner:
    """``reward``: ``batch -> rewards [B, H_e]`` replacing the stored rewards in the TD target (a
    learned dense reward, ``acob.progress.reward_fn``); None reads ``batch.rewards``."""
    cfg = graphs.model
    cdims = cfg.critic_dims()
    body = np.asarray(cfg.body_dims_mask())
    actor_opt = make_optimizer(acob.actor_lr, acob.max_grad_norm, acob.weight_decay)
    critic_opt = make_optimizer(acob.critic_lr, acob.max_grad_norm, acob.weight_decay)
    il_opt = il_optimizer(acob)
    csteps = cfg.critic_steps()

    def rep(a):
        return critic_action_repr(a, cdims, csteps)

    def critic_of(params):
        from flax import nnx  # local: keeps module import light for stream workers

        return nnx.merge(graphs.critic, params)

    def contexts(state: ACoBState, batch: Transition, key: str):
        ctx = getattr(batch, key)
        if ctx is not None:
            return ctx
        obs_key = "obs" if key == "ctx" else "obs_next"
        obs = getattr(batch, obs_key)
        if state.prefix is None or obs is None:
            raise KeyError(f"batch needs {key!r} (or {obs_key!r} with prefix weights in the state)")
        ctx, _ = policy.encode(graphs, jax.lax.stop_gradient(state.prefix), obs)
        return jax.tree.map(jax.lax.stop_gradient, ctx)

    # ---- critic (Eqs. 6-10) ------------------------------------------------
    def bootstrap_action(state: ACoBState, batch: Transition, rng):
        """The bootstrap action decoded by the *current* theta at z_{t+1} (Eq. 6)."""
        ctx_next: Context = contexts(state, batch, "ctx_next")
        noise = jax.random.normal(rng, batch.a_exec.shape, jnp.float32)
        return jax.lax.stop_gradient(policy.sample(graphs, state.expert, state.lora, ctx_next, noise))

    def critic_terms(critic_params, state: ACoBState, batch: Transition, rng, a_next=None):
        _check_batch(batch, Transition, "critic")
        if a_next is None:
            a_next = bootstrap_action(state, batch, rng)
        q_next = critic_of(state.target_critic)(batch.feat_next, batch.state_next, rep(a_next)).q
        rewards = batch.rewards if reward is None else jax.lax.stop_gradient(reward(batch))
        y = losses.td_target(rewards, batch.done, jax.lax.stop_gradient(q_next), acob.gamma)
        critic = critic_of(critic_params)
        omega = critic.omega(batch.feat, batch.state)
        v = critic.value_fn(omega)
        adv_exec = critic.advantage_fn(omega, rep(batch.a_exec))
        q = v + adv_exec
        rl = batch.rl_mask.astype(jnp.float32)
        c = batch.c * rl
        td = losses.td_loss(q, y, rl)
        # The ranking loss (Eq. 9) shapes A only: through a stop-gradient omega it cannot move the
        # feature projection that V shares with A.
        omega_a = jax.lax.stop_gradient(omega)
        adv_exec_r = critic.advantage_fn(omega_a, rep(batch.a_exec))
        adv_prop = critic.advantage_fn(omega_a, rep(batch.a_prop))
        rank = losses.rank_loss(adv_exec_r, adv_prop, c, acob.rank_margin)
        loss = losses.critic_loss(td, rank, acob.lambda_rank)
        gap = losses.masked_mean(jnp.mean(adv_exec_r - adv_prop, axis=0), c)
        metrics = {
            "critic_loss": loss,
            "td_loss": td,
            "rank_loss": rank,
            "q_mean": losses.masked_mean(jnp.mean(q, 0), rl),
            "target_mean": losses.masked_mean(y, rl),
            "adv_gap_corrections": gap,
            "correction_fraction": jnp.sum(c) / jnp.maximum(jnp.sum(rl), 1.0),
        }
        if acob.cql_alpha > 0:
            pen = cal_ql_term(critic, omega, v, q, state, batch, jax.random.fold_in(rng, 1), rl)
            loss = loss + acob.cql_alpha * pen
            metrics.update(critic_loss=loss, cql_penalty=pen)
        return loss, metrics

    def cal_ql_term(critic, omega, v, q, state: ACoBState, batch: Transition, rng, rl):
        """Cal-QL's penalty (losses.cal_ql_penalty) over ConRFT's three kinds of action, ``cql_actions``
        of each, every one scored at z_t and floored by the batch's Monte Carlo return: uniform in
        the model's action box [-1, 1], and the current theta's at z_t and at z_{t+1}, each decode
        with its own noise."""
        if batch.mc_return is None:
            raise KeyError("ACoBConfig.cql_alpha > 0 needs batch.mc_return (stream.buffers.ReplayBuffer computes it)")
        n, shape = acob.cql_actions, batch.a_exec.shape
        k_uni, k_now, k_next = jax.random.split(rng, 3)
        uniform = jax.random.uniform(k_uni, (n, *shape), jnp.float32, -1.0, 1.0)

        def decoded(which, key):
            ctx: Context = contexts(state, batch, which)

            def one(noise):
                return policy.sample(graphs, state.expert, state.lora, ctx, noise)

            return jax.lax.map(one, jax.random.normal(key, (n, *shape), jnp.float32))

        a = jnp.concatenate([uniform, decoded("ctx", k_now), decoded("ctx_next", k_next)])  # [3N, B, H, D]
        a = jax.lax.stop_gradient(a)
        q_sampled = jax.vmap(lambda x: v + critic.advantage_fn(omega, rep(x)))(a)  # [3N, K, B]
        clip = (-float("inf"), float("inf")) if acob.cql_clip_diff is None else acob.cql_clip_diff
        return losses.cal_ql_penalty(q, q_sampled, batch.mc_return, rl, acob.cql_temperature, clip)

    def critic_update(state: ACoBState, batch: Transition, rng, a_next=None):
        grads, m = jax.grad(critic_terms, has_aux=True)(state.critic, state, batch, rng, a_next)
        updates, opt = critic_opt.update(grads, state.critic_opt, state.critic)
        m["critic_grad_norm"] = _global_norm(grads)
        return state.replace(critic=optax.apply_updates(state.critic, updates), critic_opt=opt), m

    def target_update(state: ACoBState, batch=None, rng=None):
        return state.replace(target_critic=polyak(state.target_critic, state.critic, acob.tau)), {}

    # ---- actor (Eqs. 11-15) -------------------------------------------------
    def actor_terms(lora, state: ACoBState, batch: Transition, rng):
        _check_batch(batch, Transition, "actor")
        ctx: Context = contexts(state, batch, "ctx")
        k_dec, k_eta, k_bc = jax.random.split(rng, 3)
        a_exec = batch.a_exec
        eps = jax.random.normal(k_dec, a_exec.shape, jnp.float32)
        # Current theta and frozen reference decode with the same noise (Eq. 11).
        if acob.pair_reference_decode:
            a_theta, a_ref = policy.sample_pair(graphs, state.expert, lora, state.lora_ref, ctx, eps)
        else:
            a_theta = policy.sample(graphs, state.expert, lora, ctx, eps)
            a_ref = policy.sample(graphs, state.expert, state.lora_ref, ctx, eps)
        a_ref = jax.lax.stop_gradient(a_ref)
        # Critic parameters are held fixed: theta is reached only through a_hat_theta.
        critic = critic_of(jax.lax.stop_gradient(state.critic))
        omega = jax.lax.stop_gradient(critic.omega(batch.feat, batch.state))
        adv_theta = critic.advantage_fn(omega, rep(a_theta))
        adv_ref = jax.lax.stop_gradient(critic.advantage_fn(omega, rep(a_ref)))
        adv_prop = jax.lax.stop_gradient(critic.advantage_fn(omega, rep(batch.a_prop)))
        rl = batch.rl_mask.astype(jnp.float32)
        c = batch.c * rl
        if acob.policy_signal == "relative_advantage":
            if acob.paired_comparison == "advantage":
                delta = losses.relative_advantage(adv_theta, adv_ref, adv_prop, c)
            else:  # independently aggregated Q values (the no_critic_preference ablation)
                v = jax.lax.stop_gradient(critic.value_fn(omega))
                q_t, q_r, q_p = (jnp.min(v + a, axis=0) for a in (adv_theta, adv_ref, adv_prop))
                delta = q_t - jax.lax.stop_gradient(q_r + c * jax.nn.relu(q_p - q_r))
            scale = (
                jax.lax.stop_gradient(losses.advantage_spread(adv_ref, rl))
                if acob.rel_scale == "advantage_spread"
                else 1.0
            )
            # Eq. 12 with m_pi and kappa in units of the scale: s * L(Delta / s; m_pi, kappa).
            rel = scale * losses.relative_loss(delta / scale, acob.rel_margin, acob.rel_kappa, rl)
        else:  # direct sampled-action Q maximisation (ConRFT / no_relative_advantage)
            v = jax.lax.stop_gradient(critic.value_fn(omega))
            delta = jnp.min(adv_theta, axis=0) - jnp.min(adv_ref, axis=0)
            rel = -losses.masked_mean(jnp.mean(v + adv_theta, axis=0), rl)
        # Flow-matching BC on demos, successful executions and effective corrections (Eq. 13).
        # The critic scores a_exec; BC imitates batch.bc_target (a demonstration's clean labels).
        a_bc = batch.bc_target
        eta = sample_flow_time(k_eta, a_bc.shape[0])
        eps_bc = jax.random.normal(k_bc, a_bc.shape, jnp.float32)
        x_eta = eta[:, None, None] * eps_bc + (1.0 - eta[:, None, None]) * a_bc
        v_pred = merge_expert(graphs, state.expert, lora)(ctx, x_eta, eta)
        chi = losses.behavior_mask(batch.success, c) if acob.bc_mask == "behavior" else c
        if acob.bc_rows == "replay" and batch.from_c is not None:
            chi = chi * (1.0 - batch.from_c)  # corrections at the rate R holds them
        bc = losses.flow_matching_bc_loss(v_pred, eps_bc, a_bc, chi)
        ref = losses.reference_loss(a_theta, a_ref, body)
        ramp = (
            jnp.clip(state.step.astype(jnp.float32) / acob.rel_ramp_cycles, 0.0, 1.0)
            if acob.rel_ramp_cycles > 0
            else 1.0
        )
        loss = losses.actor_loss(bc, ramp * rel, ref, acob.actor_weights)
        metrics = {
            "actor_loss": loss,
            "bc_loss": bc,
            "rel_loss": rel,
            "ref_loss": ref,
            "delta_adv_mean": losses.masked_mean(delta, rl),
            "delta_adv_positive": losses.masked_mean((delta > 0).astype(jnp.float32), rl),
            "behavior_fraction": jnp.mean(chi),
            "actor_correction_fraction": jnp.mean(c),
            "rel_weight": acob.actor_weights[1] * jnp.asarray(ramp, jnp.float32),
        }
        return loss, metrics

    def actor_update(state: ACoBState, batch: Transition, rng):
        grads, m = jax.grad(actor_terms, has_aux=True)(state.lora, state, batch, rng)
        m["actor_grad_norm"] = _global_norm(grads)
        if acob.freeze_policy:  # the control arm: the same computation, theta left as it is
            return state.replace(step=state.step + 1), m
        updates, opt = actor_opt.update(grads, state.actor_opt, state.lora)
        return state.replace(lora=optax.apply_updates(state.lora, updates), actor_opt=opt, step=state.step + 1), m

    def joint_update(state: ACoBState, batch: Transition, rng, a_next=None):
        """Critic and actor gradients from the same state, applied together."""
        k_c, k_a = jax.random.split(rng)
        with_critic, mc = critic_update(state, batch, k_c, a_next)
        with_actor, ma = actor_update(state, batch, k_a)  # the actor sees the pre-update critic
        merged = with_critic.replace(lora=with_actor.lora, actor_opt=with_actor.actor_opt, step=with_actor.step)
        return merged, {**mc, **ma}

    n_c = int(acob.critic_updates)

    def cta_cycle(state: ACoBState, batch: Transition, rng):
        """N_c - 1 critic-only updates, then one joint critic-actor update, targets after each.

        theta is the same in all N_c critic updates (the actor steps last), so with
        ``share_bootstrap_decode`` they share one bootstrap decode (one noise draw) of the batch.
        """
        keys = jax.random.split(rng, n_c + 1)
        a_next = bootstrap_action(state, batch, keys[n_c]) if acob.share_bootstrap_decode else None
        first = None
        for k in keys[: n_c - 1]:
            state, m1 = critic_update(state, batch, k, a_next)
            state, _ = target_update(state)
            first = m1["td_loss"] if first is None else first
        state, m2 = joint_update(state, batch, keys[n_c - 1], a_next)
        state, _ = target_update(state)
        m = dict(m2)
        m["td_loss_first"] = m2["td_loss"] if first is None else first
        return state, m

    def critic_warmup(state: ACoBState, batch: Transition, rng):
        """Algorithm 1's warm-up body: N_c critic updates (with target updates), theta untouched."""
        m = {}
        keys = jax.random.split(rng, n_c + 1)
        a_next = bootstrap_action(state, batch, keys[n_c]) if acob.share_bootstrap_decode else None
        for k in keys[:n_c]:
            state, m = critic_update(state, batch, k, a_next)
            state, _ = target_update(state)
        return state, m

    # ---- Stage I: full-parameter flow-matching imitation ---------------------
    def il_terms(params, il: ILState, batch: ILBatch, rng):
        _check_batch(batch, ILBatch, "Stage-I")
        vla = merge_vla(graphs, params, il.lora)
        actions = batch.actions
        k_eta, k_eps = jax.random.split(rng)
        ctx, _ = vla.encode_prefix(batch.obs)
        eta = sample_flow_time(k_eta, actions.shape[0])
        eps = jax.random.normal(k_eps, actions.shape, jnp.float32)
        x_eta = eta[:, None, None] * eps + (1.0 - eta[:, None, None]) * actions
        v = vla.expert(ctx, x_eta, eta)
        mask = jnp.ones(actions.shape[:1], jnp.float32) if batch.mask is None else batch.mask
        loss = losses.flow_matching_bc_loss(v, eps, actions, mask)
        return loss, {"il_loss": loss}

    def il_step(il: ILState, batch: ILBatch, rng):
        grads, m = jax.grad(il_terms, has_aux=True)(il.params, il, batch, rng)
        updates, opt = il_opt.update(grads, il.opt_state, il.params)
        m["il_grad_norm"] = _global_norm(grads)
        return il.replace(params=optax.apply_updates(il.params, updates), opt_state=opt, step=il.step + 1), m

    def sample(lora, expert_base, ctx, noise):
        return policy.sample(graphs, expert_base, lora, ctx, noise)

    fns = dict(
        critic_update=critic_update,
        actor_update=actor_update,
        joint_update=joint_update,
        target_update=target_update,
        cta_cycle=cta_cycle,
        critic_warmup=critic_warmup,
        il_step=il_step,
    )
    if jit:
        kw = {"donate_argnums": (0,)} if donate else {}
        fns = {k: _commit_state(jax.jit(f, **kw)) for k, f in fns.items()}
        sample = jax.jit(sample)
    return Learner(**fns, sample=sample)
