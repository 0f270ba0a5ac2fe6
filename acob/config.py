"""Typed configs for the ACoB model and learner, with the tiny / small / pi05 presets.

Inspect a preset's parameter counts (shapes only, nothing allocated):

    python -m experiments.inspect_model --preset=pi05
"""

from __future__ import annotations

import dataclasses
from typing import Literal

__all__ = ["ModelConfig", "ACoBConfig", "PRESETS", "get_preset", "ATTENTION_IMPLS", "VARIANTS"]

ATTENTION_IMPLS = ("einsum", "xla", "cudnn")
# pi05: the state discretised into the prefix, flow time through adaRMSNorm (pi0.5).
# pi0: the state as one continuous token at the head of the expert's suffix, flow time fused
# into each action token by an MLP, plain RMSNorm (pi0, as openpi builds it).
VARIANTS = ("pi05", "pi0")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Every size of the VLA (prefix F, action expert G, LoRA) and the critic ensemble.

    The prefix and the expert share depth, heads and head dim, as in pi0/pi0.5:
    the expert's queries attend to the prefix's per-layer keys and values.
    """

    # Prefix transformer (Gemma-shaped): the frozen multimodal encoder F.
    width: int = 2048
    depth: int = 18
    mlp_dim: int = 16384
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256
    vocab_size: int = 257152
    max_text_tokens: int = 48
    # Vision tower (SigLIP-shaped ViT), one image per camera slot.
    num_cameras: int = 3
    image_size: int = 224
    patch_size: int = 14
    vision_width: int = 1152
    vision_depth: int = 27
    vision_mlp_dim: int = 4304
    vision_heads: int = 16
    # Privileged-feature path: replaces image tokens when nothing is rendered.
    privileged_dim: int = 32
    num_privileged_tokens: int = 8
    # Robot state, discretised into the prefix as in pi0.5 (variant "pi0": a suffix token).
    variant: str = "pi05"
    state_dim: int = 19
    state_bins: int = 256
    # Action expert G (Gemma-300M-shaped).
    expert_width: int = 1024
    expert_mlp_dim: int = 4096
    action_dim: int = 32
    horizon: int = 10
    num_sample_steps: int = 10
    # LoRA on the expert's attention and MLP projections (B zero-initialised).
    lora_rank: int = 32
    lora_alpha: float = 32.0
    # Critic ensemble Q_k = V_k + A_k.
    num_critics: int = 2
    critic_hidden: int = 256
    critic_depth: int = 2
    critic_feature_dim: int = 64  # projected width of the frozen visual features in omega
    # Dims of the model action that the critic sees (P_c) and that L_ref regularises (P_b);
    # None means "all dims". P_c also keeps only the first critic_action_steps steps of a chunk
    # (the part the robot executes; None: all H). A task sets all three per platform
    # (stream/task_io.py model_overrides: executed steps, every active dim, the arm dims).
    critic_action_dims: tuple[int, ...] | None = None
    body_action_dims: tuple[int, ...] | None = None
    critic_action_steps: int | None = None
    # Numerics.
    dtype: str = "float32"  # activation dtype
    param_dtype: str = "float32"
    remat: bool = False  # rematerialise expert layers (for backprop through the sampler)
    # How a decode is built (issue 15). Each switch computes the same function; benchmarks turn
    # them off to measure what each one buys.
    fuse_projections: bool = True  # q/k/v in one matmul and gate/up in one (their LoRA A's likewise)
    attention_impl: str = "einsum"  # einsum softmax, or jax.nn.dot_product_attention: "xla", "cudnn"
    decode_unroll: int = 1  # lax.scan unroll over the Euler steps
    layer_unroll: int = 1  # lax.scan unroll over the expert's layers

    def __post_init__(self):
        for name in (
            "width",
            "depth",
            "mlp_dim",
            "num_heads",
            "num_kv_heads",
            "head_dim",
            "expert_width",
            "expert_mlp_dim",
            "action_dim",
            "horizon",
            "num_sample_steps",
            "num_critics",
            "lora_rank",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"ModelConfig.{name} must be positive, got {getattr(self, name)}")
        if self.variant not in VARIANTS:
            raise ValueError(f"ModelConfig.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.attention_impl not in ATTENTION_IMPLS:
            raise ValueError(
                f"ModelConfig.attention_impl must be one of {ATTENTION_IMPLS}, got {self.attention_impl!r}"
            )
        if self.decode_unroll < 1 or self.layer_unroll < 1:
            raise ValueError(
                f"ModelConfig.decode_unroll and layer_unroll must be >= 1, got {self.decode_unroll}, "
                f"{self.layer_unroll}"
            )
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads={self.num_heads} must be a multiple of num_kv_heads={self.num_kv_heads}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size={self.image_size} must be a multiple of patch_size={self.patch_size}")
        if self.critic_action_steps is not None and not 1 <= self.critic_action_steps <= self.horizon:
            raise ValueError(
                f"ModelConfig.critic_action_steps={self.critic_action_steps} must be in [1, horizon={self.horizon}]"
            )
        for name in ("critic_action_dims", "body_action_dims"):
            dims = getattr(self, name)
            if dims is not None and (not dims or any(not 0 <= i < self.action_dim for i in dims)):
                raise ValueError(f"ModelConfig.{name}={dims} must be non-empty indices in [0, {self.action_dim})")

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def prefix_len(self, use_images: bool) -> int:
        obs = self.num_cameras * self.tokens_per_image if use_images else self.num_privileged_tokens
        return obs + self.max_text_tokens + (self.state_dim if self.variant == "pi05" else 0)

    def critic_dims(self) -> tuple[int, ...]:
        return tuple(range(self.action_dim)) if self.critic_action_dims is None else tuple(self.critic_action_dims)

    def critic_steps(self) -> int:
        return self.horizon if self.critic_action_steps is None else int(self.critic_action_steps)

    def body_dims_mask(self) -> tuple[bool, ...]:
        dims = set(range(self.action_dim) if self.body_action_dims is None else self.body_action_dims)
        return tuple(i in dims for i in range(self.action_dim))

    def replace(self, **kw) -> ModelConfig:
        return dataclasses.replace(self, **kw)


@dataclasses.dataclass(frozen=True)
class ACoBConfig:
    """Learner hyperparameters (Table III and Section III-B), plus the ablation switches."""

    gamma: float = 0.97  # primitive-step discount
    lambda_rank: float = 50.0  # Eq. 10
    rank_margin: float = 0.1  # m_c, Eq. 9
    # m_pi and kappa, Eq. 12 (the paper gives no values): sized to the value scale of a sparse
    # reward through gamma = 0.97 per primitive step, where advantages are about 0.01. At 0.05 the
    # hinge never saturates and, through Adam, the actor follows an uninformed critic at full
    # step size: offline on a CPU run's data (docs/results.md), 200 cycles of the full objective
    # moved the policy 0.045 from Stage I at 0.05, 0.028 at 0.005 (BC alone: 0.022; two noise
    # draws of Stage I differ by 0.037).
    rel_margin: float = 0.005  # m_pi, Eq. 12
    rel_kappa: float = 0.005  # kappa, Eq. 12
    # How m_pi and kappa are read. "fixed": in value units, as Eq. 12 writes them. "advantage_spread":
    # as multiples of the batch's spread of reference advantages (std of A_k(z, a_ref) over k and
    # the batch), so that the hinge saturates once theta beats the reference by a fraction of what
    # the critic can tell apart: with fixed margins larger than the whole value scale (values near
    # 0.016 against m_pi = 0.05) the hinge never saturates and, through Adam, the actor follows
    # the critic's gradient at full step size however uninformative the critic is.
    # Measured (docs/results.md, offline drift of a CPU run): "advantage_spread" cut the full
    # objective's drift by a quarter but did not make Stage II help; the default stays Eq. 12's.
    rel_scale: Literal["fixed", "advantage_spread"] = "fixed"
    # w_rel ramps in linearly over the first rel_ramp_cycles actor updates after the critic's
    # warm-up (0: at full weight from the first), while the critic becomes informative.
    rel_ramp_cycles: int = 0
    correction_eps: float = 1e-3  # eps_a on the critic representation
    actor_weights: tuple[float, float, float] = (0.25, 0.5, 0.25)  # (w_BC, w_rel, w_ref), Eq. 15
    tau: float = 0.005  # Polyak rate of the target critics
    critic_lr: float = 3e-4
    actor_lr: float = 1e-4
    # Stage I: peak rate, linear warm-up, then cosine decay to il_final_lr_ratio * il_lr over
    # il_decay_steps (openpi's schedule; 0 keeps the peak after warm-up). The pipeline sets the
    # decay length to the run's Stage-I steps.
    il_lr: float = 1e-3
    il_warmup_steps: int = 100
    il_decay_steps: int = 0
    il_final_lr_ratio: float = 0.1
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    critic_updates: int = 2  # N_c of Algorithm 1: critic updates per CTA cycle (the last joint with the actor)
    # theta does not move during a cycle's critic updates, so their bootstrap actions at z_{t+1}
    # (Eq. 6) can come from one decode with one noise draw instead of N_c decodes.
    share_bootstrap_decode: bool = True
    # The actor update's theta and reference decodes (same noise, Eq. 11) as one decode over 2H
    # action tokens per sample: one pass over the expert's weights and the cached prefix for both.
    pair_reference_decode: bool = False
    # Ablation switches (Section IV-D) live here so one loss path serves every variant.
    paired_comparison: Literal["advantage", "aggregated_q"] = "advantage"  # what Eq. 11 differences
    policy_signal: Literal["relative_advantage", "q_max"] = "relative_advantage"
    # What the actor's BC term imitates: ACoB's behavioural mask max(y_suc, c_t) (Eq. 13), or the
    # corrections only (demonstrations preloaded into C and effective interventions: ConRFT).
    bc_mask: Literal["behavior", "corrections"] = "behavior"
    # Which rows of a batch BC imitates (Eq. 13 over B_n): "batch", all of them, the B/2 drawn from
    # C included, as Algorithm 1 samples; "replay", the B - B/2 drawn from R, where corrections
    # appear at the rate the operator made them (the C half still serves Eqs. 9 and 11).
    # Measured offline on a CPU stopper run's data (docs/results.md): from a Stage I that succeeds
    # 20/20 on those resets, 600 cycles of BC alone left 14/20 on both halves, 19/20 uniform over
    # R, 20/20 without any corrected row, 7/20 on corrected rows alone; the full objective 17/20
    # on both halves, 19/20 on the R half. Half of every BC batch on the few hundred corrected
    # states of a run pulls the cpu preset's small LoRA away from the rest of the task.
    bc_rows: Literal["batch", "replay"] = "replay"
    # Calibrated conservative critic (Cal-QL; ConRFT's offline stage): weight of
    # losses.cal_ql_penalty in the critic loss (0: off); the actions it samples of each of ConRFT's
    # three kinds (uniform in the action box, theta's at z_t, theta's at z_{t+1}; ConRFT: 10 each);
    # its soft-maximum temperature; and the (lo, hi) bounds of each state's difference (ConRFT's
    # cql_clip_diff_min / _max; None: unbounded, ConRFT's default).
    cql_alpha: float = 0.0
    cql_actions: int = 4
    cql_temperature: float = 1.0
    cql_clip_diff: tuple[float, float] | None = None
    # The control arm (method stage1_only): every update runs and is logged, but theta is never
    # changed, so the actor acts with the Stage-I policy through the whole Stage-II loop.
    freeze_policy: bool = False

    def __post_init__(self):
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if len(self.actor_weights) != 3 or any(w < 0 for w in self.actor_weights):
            raise ValueError(f"actor_weights must be three non-negative numbers, got {self.actor_weights}")
        if abs(sum(self.actor_weights) - 1.0) > 1e-6:
            raise ValueError(f"actor_weights must sum to one (Eq. 15), got {self.actor_weights}")
        if not self.il_lr > 0 or self.il_warmup_steps < 0 or self.il_decay_steps < 0:
            raise ValueError(
                f"Stage-I schedule needs il_lr > 0 and non-negative step counts, got il_lr={self.il_lr}, "
                f"il_warmup_steps={self.il_warmup_steps}, il_decay_steps={self.il_decay_steps}"
            )
        if not 0.0 <= self.il_final_lr_ratio <= 1.0:
            raise ValueError(f"il_final_lr_ratio must be in [0, 1], got {self.il_final_lr_ratio}")
        if self.critic_updates < 1:
            raise ValueError(f"critic_updates (N_c) must be >= 1, got {self.critic_updates}")
        if not self.rel_kappa > 0:
            raise ValueError(f"rel_kappa must be > 0, got {self.rel_kappa}")
        if self.rel_scale not in ("fixed", "advantage_spread"):
            raise ValueError(f"rel_scale must be 'fixed' or 'advantage_spread', got {self.rel_scale!r}")
        if self.rel_ramp_cycles < 0:
            raise ValueError(f"rel_ramp_cycles must be >= 0, got {self.rel_ramp_cycles}")
        if self.paired_comparison not in ("advantage", "aggregated_q"):
            raise ValueError(f"paired_comparison must be 'advantage' or 'aggregated_q', got {self.paired_comparison!r}")
        if self.policy_signal not in ("relative_advantage", "q_max"):
            raise ValueError(f"policy_signal must be 'relative_advantage' or 'q_max', got {self.policy_signal!r}")
        if self.bc_rows not in ("batch", "replay"):
            raise ValueError(f"bc_rows must be 'batch' or 'replay', got {self.bc_rows!r}")
        if self.bc_mask not in ("behavior", "corrections"):
            raise ValueError(f"bc_mask must be 'behavior' or 'corrections', got {self.bc_mask!r}")
        if self.cql_clip_diff is not None and not (
            len(self.cql_clip_diff) == 2 and float(self.cql_clip_diff[0]) < float(self.cql_clip_diff[1])
        ):
            raise ValueError(f"cql_clip_diff must be (lo, hi) with lo < hi, or None, got {self.cql_clip_diff}")
        if self.cql_alpha < 0 or self.cql_actions < 1 or not self.cql_temperature > 0:
            raise ValueError(
                f"Cal-QL needs cql_alpha >= 0, cql_actions >= 1 and cql_temperature > 0, got "
                f"{self.cql_alpha}, {self.cql_actions}, {self.cql_temperature}"
            )

    def replace(self, **kw) -> ACoBConfig:
        return dataclasses.replace(self, **kw)


PRESETS: dict[str, ModelConfig] = {
    # CPU tests: compiles in seconds.
    "tiny": ModelConfig(
        width=32,
        depth=2,
        mlp_dim=64,
        num_heads=2,
        num_kv_heads=1,
        head_dim=16,
        vocab_size=264,
        max_text_tokens=8,
        num_cameras=2,
        image_size=16,
        patch_size=8,
        vision_width=16,
        vision_depth=1,
        vision_mlp_dim=32,
        vision_heads=2,
        privileged_dim=16,
        num_privileged_tokens=2,
        state_dim=19,
        expert_width=32,
        expert_mlp_dim=64,
        action_dim=7,
        horizon=4,
        num_sample_steps=4,
        lora_rank=4,
        lora_alpha=4.0,
        num_critics=2,
        critic_hidden=32,
        critic_depth=2,
        critic_feature_dim=16,
    ),
    # The CPU demo (two cores, minutes): between tiny and small. Twice tiny's width, the
    # paper's H = 10, eight privileged tokens: about 0.12 s a Stage-I step at B = 32 on two cores
    # (the 51-token instruction is most of the prefix), 16 px cameras.
    "cpu": ModelConfig(
        width=64,
        depth=2,
        mlp_dim=128,
        num_heads=2,
        num_kv_heads=1,
        head_dim=32,
        vocab_size=264,
        max_text_tokens=8,
        num_cameras=2,
        image_size=16,
        patch_size=8,
        vision_width=32,
        vision_depth=1,
        vision_mlp_dim=64,
        vision_heads=2,
        privileged_dim=16,
        num_privileged_tokens=8,
        state_dim=19,
        expert_width=64,
        expert_mlp_dim=128,
        action_dim=7,
        horizon=10,
        num_sample_steps=10,
        lora_rank=8,
        lora_alpha=8.0,
        num_critics=2,
        critic_hidden=128,
        critic_depth=2,
        critic_feature_dim=32,
    ),
    # Simulation training runs. As in pi0.5 the prefix costs several times the expert:
    # ~40x its parameters over ~15x its tokens (147 prefix tokens vs 10 action tokens), so that on
    # CPU, where the expert's small matmuls run far below peak, recomputing the prefix costs about
    # as many multiples of a CTA cycle as it does for pi0.5 on a GPU.
    "small": ModelConfig(
        width=768,
        depth=6,
        mlp_dim=3072,
        num_heads=4,
        num_kv_heads=1,
        head_dim=64,
        vocab_size=264,
        max_text_tokens=32,
        num_cameras=2,
        image_size=64,
        patch_size=8,
        vision_width=128,
        vision_depth=2,
        vision_mlp_dim=256,
        vision_heads=4,
        privileged_dim=64,
        num_privileged_tokens=96,
        state_dim=19,
        expert_width=64,
        expert_mlp_dim=256,
        action_dim=7,
        horizon=10,
        num_sample_steps=10,
        lora_rank=8,
        lora_alpha=8.0,
        num_critics=2,
        critic_hidden=256,
        critic_depth=2,
        critic_feature_dim=64,
    ),
    # pi0.5 shapes: Gemma-2B prefix, Gemma-300M expert, SigLIP-So400m/14 at 224x224.
    "pi05": ModelConfig(
        dtype="bfloat16",
        param_dtype="bfloat16",
        remat=True,
        max_text_tokens=48,
        num_cameras=3,
        lora_rank=32,
        lora_alpha=32.0,
        action_dim=32,
        horizon=10,
    ),
}


def get_preset(name: str, **overrides) -> ModelConfig:
    """Returns the named preset with ``overrides`` applied."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides) if overrides else PRESETS[name]
