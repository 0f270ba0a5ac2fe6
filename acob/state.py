"""Learner state pytrees and their initialisation (Stage I and Stage II).

NNX modules are split into a static graphdef (``Graphs``, closed over by the
jitted update functions) and plain parameter state (the ``flax.struct``
dataclasses below), as openpi's TrainState does. ``ACoBState`` holds no prefix
weights unless the no_kv_cache mode asks for them: with cached contexts the
learner needs only the expert, its LoRA and the critics.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct

from acob.config import ACoBConfig, ModelConfig
from acob.critic import CriticEnsemble
from acob.lora import split_trainable, zero_lora_b
from acob.vla import VLA, ActionExpert, PrefixEncoder

__all__ = [
    "Graphs",
    "ILState",
    "ACoBState",
    "make_optimizer",
    "il_schedule",
    "il_optimizer",
    "init_il",
    "init_acob",
    "critic_feature_dim",
    "merge_vla",
    "merge_expert",
    "rebuild",
]


@dataclasses.dataclass(frozen=True)
class Graphs:
    """Static structure (NNX graphdefs) the update functions close over."""

    model: ModelConfig
    vla: Any
    prefix: Any
    expert: Any
    critic: Any
    feature_dim: int


@struct.dataclass
class ILState:
    """Stage I: full-parameter imitation of the whole VLA (LoRA held at zero effect)."""

    step: jax.Array
    params: nnx.State  # every non-LoRA parameter of the VLA (prefix, vision, expert)
    lora: nnx.State  # untouched in Stage I
    opt_state: Any


@struct.dataclass
class ACoBState:
    """Stage II learner state: frozen (psi, theta_0), trainable theta, critics and targets."""

    step: jax.Array
    expert: nnx.State  # psi: the frozen Stage-I action expert
    lora: nnx.State  # theta: trainable LoRA
    lora_ref: nnx.State  # theta_0: the frozen reference LoRA (zero effect)
    critic: nnx.State
    target_critic: nnx.State
    actor_opt: Any
    critic_opt: Any
    prefix: nnx.State | None = None  # only for the no_kv_cache mode (M1)


def make_optimizer(lr, max_grad_norm: float, weight_decay: float = 0.0) -> optax.GradientTransformation:
    """Global-norm clipping then AdamW; ``lr`` a number or an optax schedule."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adamw(lr, weight_decay=weight_decay))


def il_schedule(acob: ACoBConfig) -> optax.Schedule:
    """Stage-I rate: linear warm-up to ``il_lr``, then cosine decay over ``il_decay_steps``."""
    warm = max(int(acob.il_warmup_steps), 1)
    if acob.il_decay_steps <= warm:
        return optax.join_schedules(
            [optax.linear_schedule(0.0, acob.il_lr, warm), optax.constant_schedule(acob.il_lr)], [warm]
        )
    return optax.warmup_cosine_decay_schedule(
        0.0, acob.il_lr, warm, int(acob.il_decay_steps), end_value=acob.il_lr * acob.il_final_lr_ratio
    )


def il_optimizer(acob: ACoBConfig) -> optax.GradientTransformation:
    """The one Stage-I optimiser (state and update functions must agree on its structure)."""
    return make_optimizer(il_schedule(acob), acob.max_grad_norm, acob.weight_decay)


def critic_feature_dim(cfg: ModelConfig, use_images: bool) -> int:
    """Width of the frozen features in omega: pooled vision per camera, or the privileged vector."""
    return cfg.num_cameras * cfg.vision_width if use_images else cfg.privileged_dim


def _graphs(cfg: ModelConfig, vla: VLA, critic: CriticEnsemble, feature_dim: int) -> Graphs:
    return Graphs(
        model=cfg,
        vla=nnx.graphdef(vla),
        prefix=nnx.graphdef(vla.prefix),
        expert=nnx.graphdef(vla.expert),
        critic=nnx.graphdef(critic),
        feature_dim=feature_dim,
    )


def rebuild(graphs: Graphs, cfg: ModelConfig) -> Graphs:
    """The same parameters under another build of the model (``cfg`` may change only how a forward is
    built: fusion, attention kernel, unrolling); graphdefs from an abstract init, nothing allocated."""
    vla = nnx.eval_shape(lambda: VLA(cfg, rngs=nnx.Rngs(0)))
    critic = nnx.eval_shape(lambda: CriticEnsemble(cfg, graphs.feature_dim, rngs=nnx.Rngs(0)))
    new = _graphs(cfg, vla, critic, graphs.feature_dim)
    same = jax.tree.structure(nnx.state(vla)) == jax.tree.structure(
        nnx.state(nnx.eval_shape(lambda: VLA(graphs.model, rngs=nnx.Rngs(0))))
    )
    if not same:
        raise ValueError("rebuild: the new ModelConfig changes the parameters, not only how a forward is built")
    return new


def merge_vla(graphs: Graphs, params: nnx.State, lora: nnx.State) -> VLA:
    return nnx.merge(graphs.vla, lora, params)


def merge_expert(graphs: Graphs, base: nnx.State, lora: nnx.State) -> ActionExpert:
    return nnx.merge(graphs.expert, lora, base)


def merge_prefix(graphs: Graphs, prefix: nnx.State) -> PrefixEncoder:
    return nnx.merge(graphs.prefix, prefix)


def init_il(
    cfg: ModelConfig, acob: ACoBConfig, rng: jax.Array, *, use_images: bool = False, with_optimizer: bool = True
):
    """-> (graphs, ILState) for Stage I from a random initialisation (``opt_state`` None without optimiser)."""
    k_vla, k_critic = jax.random.split(rng)
    vla = VLA(cfg, rngs=nnx.Rngs(k_vla))
    critic = CriticEnsemble(cfg, critic_feature_dim(cfg, use_images), rngs=nnx.Rngs(k_critic))
    graphs = _graphs(cfg, vla, critic, critic_feature_dim(cfg, use_images))
    _, lora, params = split_trainable(vla)
    lora = zero_lora_b(lora)
    opt_state = il_optimizer(acob).init(params) if with_optimizer else None
    return graphs, ILState(step=jnp.zeros((), jnp.int32), params=params, lora=lora, opt_state=opt_state)


def init_acob(graphs: Graphs, il: ILState, acob: ACoBConfig, rng: jax.Array, *, keep_prefix: bool = False) -> ACoBState:
    """Stage II from a Stage-I state: freeze (F, psi), fresh zero-effect LoRA theta = theta_0, new critics."""
    if graphs.model.variant != "pi05":
        # The stream stores only the prefix cache as z_t; pi0's expert also reads the state.
        raise ValueError(
            f"Stage II trains the pi0.5 expert; variant {graphs.model.variant!r} is Stage I only (the pi0_bc baseline)"
        )
    k_lora, k_critic = jax.random.split(rng)

    # Own copies: the learner donates its state, which must not free the Stage-I buffers.
    def copy(t):
        return jax.tree.map(jnp.array, t)

    expert_base = copy(il.params["expert"])
    prefix = copy(il.params["prefix"]) if keep_prefix else None
    # A fresh LoRA draw (A random, B = 0): theta = theta_0 reproduces the Stage-I expert exactly.
    fresh = ActionExpert(graphs.model, rngs=nnx.Rngs(k_lora))
    _, lora, _ = split_trainable(fresh)
    lora = zero_lora_b(lora)
    critic = CriticEnsemble(graphs.model, graphs.feature_dim, rngs=nnx.Rngs(k_critic))
    critic_params = nnx.state(critic, nnx.Param)
    actor_opt = make_optimizer(acob.actor_lr, acob.max_grad_norm, acob.weight_decay)
    critic_opt = make_optimizer(acob.critic_lr, acob.max_grad_norm, acob.weight_decay)
    return ACoBState(
        step=jnp.zeros((), jnp.int32),
        expert=expert_base,
        lora=lora,
        lora_ref=copy(lora),
        critic=critic_params,
        target_critic=copy(critic_params),
        actor_opt=actor_opt.init(lora),
        critic_opt=critic_opt.init(critic_params),
        prefix=prefix,
    )
