"""Methods and ablations as switches on one learner (Section IV-B/D): no copies of any loss.

    acob                    the full method (Table III weights)
    stage1_only             the control arm: the Stage-I policy through the very same Stage-II loop (actor,
                            operator, store, learner updates, publication, lockstep), theta never changed
    bc_only                 pi0.5 BC: Stage I only, on Table II's SFT budget (more demos, more steps)
    pi0_bc                  pi0 BC: the same, on the pi0 variant of the model (ModelConfig.variant)
    conrft                  ConRFT's two stages on the same VLA: an offline Cal-QL stage on the demos, then
                            online Q maximisation plus BC on demos and interventions (see below)
    robo_dopamine           conrft's learner with a dense reward: the change in a progress model's
                            prediction, fitted on one demonstration (see below)
    hil_serl                HIL-SERL's SAC agent: a compact tanh-Gaussian policy trained in full, no VLA (below)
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

conrft against ConRFT (Chen et al. 2025, its paper and code; matched / not matched):
    matched      two stages. Offline ("Cal-ConRFT"): the critic trains with TD plus Cal-QL's
                 penalty as its released code computes it (alpha 0.1; a soft maximum at
                 temperature 1 over 10 uniform actions, 10 policy actions at z_t and 10 at
                 z_{t+1}, all scored at z_t and floored by the demonstrations' Monte Carlo
                 return, with the data action's value inside it; the difference unclipped, its
                 default; tests/test_cal_ql.py checks it against a direct computation), the policy with BC weight
                 beta = 1 and Q weight eta = 0.1, on the demonstrations alone, for 2,000 CTA
                 cycles (its launcher's default), before any robot time. Online ("HIL-ConRFT"):
                 TD only (no penalty), policy loss beta * BC - eta * Q(s, pi(s)) with beta = 0.5,
                 eta = 1 (the paper's weights), the Q of the ensemble's mean at a sampled action;
                 half of each batch from the demonstration buffer, which the operator's
                 interventions join (they are also in the replay buffer), half from replay; two
                 critic updates per actor update; an ensemble of two with the minimum in the
                 target. No ACoB ranking loss, relative advantage, reference term or behaviour
                 mask: BC imitates the demonstration buffer (demos and effective interventions).
    not matched  the policy is this codebase's flow-matching action expert (LoRA over Stage I's
                 SFT weights, the same start as ACoB), not Octo with a one-step consistency head;
                 the Cal-QL actions are chunks, uniform in the model's [-1, 1] box (ConRFT's
                 are single steps in its normalised box); chunked actions (H_e of the task)
                 instead of single steps; gamma, batch size and learning rates are this
                 codebase's, shared by every method; ConRFT's released code applies BC to the
                 whole mixed batch and uses beta = 0.1 online, we follow the paper.

robo_dopamine against Robo-Dopamine (Table I's "ConRFT with dense rewards from a process reward
model adapted with one demonstration"; matched / not matched):
    matched      conrft's two stages exactly (above), with the TD target's reward replaced by a
                 process reward: progress in [0, 1] regressed on the frozen prefix features of
                 one demonstration's decision steps (labelled t / (T - 1); acob/progress.py), the
                 reward of a transition the change in predicted progress (stream/task_io.py
                 fit_progress_model fits it before Stage II; the learner reads it frozen).
    not matched  the process reward model is a small MLP on this VLA's frozen prefix features,
                 fitted here on the one demonstration (Robo-Dopamine's is a large pretrained
                 model adapted with it); the reward is progress differences alone (no sparse
                 success term), credited to a transition's last executed period; Cal-QL's Monte
                 Carlo floor in the offline stage still reads the demonstrations' sparse returns.

Shared with ACoB by every VLA baseline (conrft, robo_dopamine, bc_only, pi0_bc, stage1_only): the
backbone (this codebase's VLA at the run's preset) and Stage I's weights as the start (the same
Stage-I checkpoint where a run copies it), so that a difference between methods is the Stage-II
algorithm's. The published baselines are on Octo; no pretrained weights can be loaded here, and
every method starts from the same imitation instead. hil_serl shares nothing but the tasks, the
operator and the robot-time budget: its paper trains a compact agent from scratch.

hil_serl against HIL-SERL (Luo et al. 2024, its paper and code; matched / not matched):
    matched      no VLA and no Stage I: acob.sac's agent from scratch (tanh-Gaussian actor and an
                 ensemble of two critics, MLPs [256, 256] with LayerNorm and tanh, std in
                 [1e-5, 5]; SAC with the temperature tuned from 1e-2 to an entropy of -A/2; the
                 minimum of both critics in the target, no entropy backup, the actor on their
                 mean; Adam 3e-4; tau 0.005; batch 256; two critic updates per actor update),
                 acting one control step at a time; demonstrations in a demo buffer that every
                 intervened step joins (and replay holds every step); each batch half from
                 each (RLPD's 50/50). From images: a CNN per camera with a 256-wide bottleneck,
                 its features trained by the critic and read by the actor through a stop-gradient.
    not matched  the CNN is small and trained from scratch (HIL-SERL: a frozen ImageNet
                 ResNet-10 with learned spatial embeddings); the gripper is one continuous
                 action dim (HIL-SERL's learned-gripper setups add a discrete grasp critic);
                 updates are paced at the shared robot-time rate (HIL-SERL's learner runs
                 freely); gamma is this codebase's 0.97 (HIL-SERL's default too).
"""

from __future__ import annotations

import dataclasses

from acob.config import ACoBConfig

__all__ = ["ACOB_PACE", "ABLATIONS", "METHODS", "SERL_PACE", "MethodSpec", "method_spec"]

METHODS = ("acob", "stage1_only", "bc_only", "pi0_bc", "conrft", "robo_dopamine", "hil_serl")
ABLATIONS = ("none", "no_critic_preference", "no_actor_bc", "no_relative_advantage")


# ACoB: the paper gives no learner rate; 2 cycles per robot second is this codebase's choice of a
# single learner keeping up with a 15 Hz actor (about 0.13 cycles per control step), the value
# every ACoB result in docs/results.md ran at.
ACOB_PACE = 2.0
# HIL-SERL (Luo et al. 2024) and ConRFT's online stage (Chen et al. 2025, on HIL-SERL's learner
# code): the learner runs freely beside the actor at an update-to-data ratio of one or more per
# environment step; here one update per 15 Hz control step.
SERL_PACE = 15.0


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    acob: ACoBConfig
    online: bool = True  # Stage II runs at all
    stage1: bool = True  # Stage I imitation initialises the policy
    agent: str = "vla"  # "vla": this codebase's VLA and learner; "sac": acob.sac's compact agent (hil_serl)
    demo_fraction: float = 0.0  # share of each batch drawn from the demonstration buffer (conrft, hil_serl: 0.5)
    sft_budget: bool = False  # Table II's SFT demos and steps (the BC baselines) instead of Stage I's
    model: tuple = ()  # ModelConfig overrides as (field, value) pairs (pi0_bc: the pi0 variant)
    offline: ACoBConfig | None = None  # an offline stage's learner config (conrft) ...
    offline_cycles: int = 0  # ... and its CTA cycles on the demonstrations, before the robot acts
    # The learner's pace, in CTA cycles (SAC updates for hil_serl) per second of committed robot
    # time (a run's --updates_per_robot_s overrides it): each method's own, from its paper.
    updates_per_robot_s: float = ACOB_PACE
    # The TD target's reward (stream.learner_loop.REWARDS): the task's sparse reward, or the
    # change in a progress model's prediction fitted on one demonstration (robo_dopamine).
    reward: str = "env"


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
    if method == "stage1_only":
        return MethodSpec(acob=acob.replace(freeze_policy=True))
    if method == "bc_only":
        return MethodSpec(acob=acob, online=False, sft_budget=True)
    if method == "pi0_bc":
        return MethodSpec(acob=acob, online=False, sft_budget=True, model=(("variant", "pi0"),))
    if method in ("conrft", "robo_dopamine"):
        # Weights (w_BC, w_Q, w_ref), normalised as Eq. 15's are (Adam makes the scale moot).
        common = dict(policy_signal="q_max", lambda_rank=0.0, bc_mask="corrections", bc_rows="batch", cql_actions=10)
        offline = acob.replace(**common, actor_weights=_renormalise((1.0, 0.1, 0.0)), cql_alpha=0.1)
        online = acob.replace(**common, actor_weights=_renormalise((0.5, 1.0, 0.0)))
        return MethodSpec(
            acob=online,
            demo_fraction=0.5,
            offline=offline,
            offline_cycles=2000,
            updates_per_robot_s=SERL_PACE,
            reward="progress" if method == "robo_dopamine" else "env",
        )
    if method == "hil_serl":
        return MethodSpec(acob=acob, stage1=False, agent="sac", demo_fraction=0.5, updates_per_robot_s=SERL_PACE)
    w_bc, w_rel, w_ref = acob.actor_weights
    if ablation == "no_critic_preference":
        acob = acob.replace(lambda_rank=0.0, paired_comparison="aggregated_q")
    elif ablation == "no_actor_bc":
        acob = acob.replace(actor_weights=_renormalise((0.0, w_rel, w_ref)))
    elif ablation == "no_relative_advantage":
        acob = acob.replace(policy_signal="q_max")
    return MethodSpec(acob=acob)
