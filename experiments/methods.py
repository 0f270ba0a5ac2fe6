"""Methods and ablations as switches on one learner (Section IV-B/D): no copies of any loss.

    acob                    the full method (Table III weights)
    bc_only                 pi0.5 BC: Stage I only, on Table II's SFT budget (more demos, more steps)
    pi0_bc                  pi0 BC: the same, on the pi0 variant of the model (ModelConfig.variant)
    qmax_bc                 ConRFT-style online objective: BC weight 0.1, direct Q maximisation weight 1.0
    hil_serl                compact policy from scratch, Q maximisation, 50/50 demo/online sampling
    ablation no_critic_preference   lambda_rank = 0, and the paired comparison uses aggregated Q differences
    ablation no_actor_bc            w_BC = 0, the remaining weights renormalised
    ablation no_relative_advantage  the RL term maximises sampled-action Q directly

pi0_bc against openpi's pi0 (matched / not matched):
    matched      the state as one continuous token at the head of the action expert's suffix
                 (a linear projection), seen by the action tokens but not seeing them; flow time
                 as a sine-cosine embedding concatenated to each action token and mixed by a
                 two-layer swish MLP; plain RMSNorm in the expert (no adaRMSNorm); the prefix
                 holds images (or the privileged tokens) and the instruction only; the same
                 flow-matching loss, Beta time schedule and Euler sampler as pi0.5 here.
    not matched  the model sizes are the preset's (the same as pi0.5's here, not PaliGemma's
                 pretrained weights: both start from scratch in simulation); pi0's prefix uses
                 PaliGemma's prefix-LM attention, ours is bidirectional over the whole prefix as
                 for pi0.5 here.
"""

from __future__ import annotations

import dataclasses

from acob.config import ACoBConfig

__all__ = ["METHODS", "ABLATIONS", "MethodSpec", "method_spec"]

METHODS = ("acob", "bc_only", "pi0_bc", "qmax_bc", "hil_serl")
ABLATIONS = ("none", "no_critic_preference", "no_actor_bc", "no_relative_advantage")


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    acob: ACoBConfig
    online: bool = True  # Stage II runs at all
    stage1: bool = True  # Stage I imitation initialises the policy
    preset_override: str | None = None  # hil_serl trains a compact policy
    demo_fraction: float = 0.0  # share of each batch drawn from the demonstrations (hil_serl: 0.5)
    sft_budget: bool = False  # Table II's SFT demos and steps (the BC baselines) instead of Stage I's
    model: tuple = ()  # ModelConfig overrides as (field, value) pairs (pi0_bc: the pi0 variant)


def _renormalise(w):
    s = sum(w)
    if s <= 0:
        raise ValueError(f"weights {w} leave nothing to optimise")
    return tuple(x / s for x in w)


def method_spec(method: str, ablation: str = "none", base: ACoBConfig = ACoBConfig()) -> MethodSpec:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if ablation not in ABLATIONS:
        raise ValueError(f"unknown ablation {ablation!r}; choose one of {ABLATIONS}")
    if ablation != "none" and method != "acob":
        raise ValueError(f"ablations apply to method 'acob', not {method!r}")
    acob = base
    if method == "bc_only":
        return MethodSpec(acob=acob, online=False, sft_budget=True)
    if method == "pi0_bc":
        return MethodSpec(acob=acob, online=False, sft_budget=True, model=(("variant", "pi0"),))
    if method == "qmax_bc":
        acob = acob.replace(policy_signal="q_max", actor_weights=_renormalise((0.1, 1.0, 0.0)))
        return MethodSpec(acob=acob)
    if method == "hil_serl":
        acob = acob.replace(policy_signal="q_max", actor_weights=(0.0, 1.0, 0.0), lambda_rank=0.0)
        return MethodSpec(acob=acob, stage1=False, preset_override="tiny", demo_fraction=0.5)
    w_bc, w_rel, w_ref = acob.actor_weights
    if ablation == "no_critic_preference":
        acob = acob.replace(lambda_rank=0.0, paired_comparison="aggregated_q")
    elif ablation == "no_actor_bc":
        acob = acob.replace(actor_weights=_renormalise((0.0, w_rel, w_ref)))
    elif ablation == "no_relative_advantage":
        acob = acob.replace(policy_signal="q_max")
    return MethodSpec(acob=acob)
