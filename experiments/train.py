"""Stage I + Stage II of one method on one task, in simulated robot minutes; resumable.

    python -m experiments.train --task=rubber_stopper_insertion --preset=small --method=acob \
        --robot_minutes=45 --out=runs/rsi_acob
    python -m experiments.train --task=rubber_stopper_insertion --method=acob --ablation=no_actor_bc ...
    python -m experiments.train --task=rubber_stopper_insertion --method=bc_only --out=runs/rsi_bc
    python -m experiments.train --task=rubber_stopper_insertion --preset=small --obs=images --out=runs/rsi_img

Rerunning the same command continues an interrupted run. Writes results.json
(see experiments/layout.py for the run directory's layout).
"""

import json

from absl import flags

from acob.config import PRESETS
from envs.operator import TAKEOVER_RULES
from experiments import cli
from experiments.logs import quiet_library_logs
from experiments.methods import ABLATIONS, METHODS
from experiments.pipeline import OBS_KINDS, TrainConfig, train
from stream.learner_loop import REWARDS
from stream.task_io import ACTION_FRAMES, CORRECTION_LABELS

D = TrainConfig()
_TASK = flags.DEFINE_string("task", D.task, "Task name (envs.TASKS).")
_PRESET = flags.DEFINE_enum("preset", D.preset, sorted(PRESETS), "Model preset.")
_METHOD = flags.DEFINE_enum("method", D.method, list(METHODS), "Method.")
_ABLATION = flags.DEFINE_enum("ablation", D.ablation, list(ABLATIONS), "Ablation of acob.")
_MINUTES = flags.DEFINE_float("robot_minutes", D.robot_minutes, "Stage-II budget in simulated robot minutes.")
_OUT = flags.DEFINE_string("out", None, "Run directory.", required=True)
_DEMOS = flags.DEFINE_string("demos", None, "Demonstration directory (default: <out>/demos, collected).")
_NUM_DEMOS = flags.DEFINE_integer("num_demos", None, "Demonstrations (default: Table II).")
_IL_STEPS = flags.DEFINE_integer("il_steps", None, "Stage-I steps (default: Table II).")
_IL_BATCH = flags.DEFINE_integer("il_batch", D.il_batch, "Stage-I batch size.")
_IL_LR = flags.DEFINE_float("il_lr", D.il_lr, "Stage-I peak learning rate (cosine decay over --il_steps).")
_IL_WARMUP = flags.DEFINE_integer("il_warmup", D.il_warmup, "Stage-I linear warm-up steps.")
_BATCH = flags.DEFINE_integer("batch", D.batch, "Stage-II batch size B.")
_ACTOR_LR = flags.DEFINE_float("actor_lr", None, "Stage II's LoRA learning rate (default: ACoBConfig.actor_lr).")
_WARMUP = flags.DEFINE_integer("warmup_steps", D.warmup_steps, "Critic warm-up steps N_w.")
_PACE = flags.DEFINE_float(
    "updates_per_robot_s",
    None,
    "CTA cycles allowed per second of committed robot time (default: the method's pace, experiments/methods.py; "
    "0: unpaced).",
)
_LOCKSTEP = flags.DEFINE_bool(
    "lockstep",
    D.lockstep,
    "The actor waits at each episode start for the learner's paced updates (results independent of machine load).",
)
_LAG = flags.DEFINE_integer(
    "lockstep_lag",
    D.lockstep_lag,
    "Pipelined lockstep: each episode start pins the learner's version of all committed robot time but the last "
    "this many episodes' (actor and learner overlap; the versions used still independent of machine speed). 0: none.",
    lower_bound=0,
)
_ROBOTS = flags.DEFINE_integer(
    "num_robots",
    D.num_robots,
    "Simulated robots the actor runs side by side (robot minutes are summed over them).",
    lower_bound=1,
)
_ACTORS = flags.DEFINE_integer(
    "num_actors",
    D.num_actors,
    "Actors as a Ray fleet, each with --num_robots robots, feeding the one learner (robot minutes sum over all).",
    lower_bound=1,
)
_RAY = flags.DEFINE_string("ray_address", None, "Ray cluster the --num_actors fleet joins (default: a local one).")
_TRIALS = flags.DEFINE_integer("eval_trials", D.eval_trials, "Autonomous evaluation trials (Stage I and final).")
_MAX_DECISIONS = flags.DEFINE_integer("max_decisions", None, "Cap episodes below Table II's horizon (quick runs).")
_OBS = flags.DEFINE_enum(
    "obs",
    D.obs,
    list(OBS_KINDS),
    "Observations: the task's privileged vector, or the rendered wrist and external cameras.",
)
_SHIFT = flags.DEFINE_integer(
    "image_shift",
    D.image_shift,
    "With --obs=images: Stage-I random-shift augmentation, pixels (0: none).",
    lower_bound=0,
)
_IMAGE_SIZE = flags.DEFINE_integer(
    "image_size",
    None,
    "With --obs=images: camera resolution (default: the "
    "preset's); the patch grows with it, keeping the preset's tokens.",
)
_HE = flags.DEFINE_integer(
    "executed_steps",
    None,
    "H_e: steps of each chunk executed (default: the task's); episodes keep the task's length in control steps.",
    lower_bound=1,
)
_FRAME = flags.DEFINE_enum(
    "action_frame",
    D.action_frame,
    list(ACTION_FRAMES),
    "The model's chunk: step-wise deltas, or arm deltas relative to the chunk's start (Stage I only).",
)
_POWER = flags.DEFINE_float(
    "action_power",
    D.action_power,
    "Power map of the arm's step deltas in model space (1: linear; below 1 resolves small steps finer).",
    lower_bound=0.05,
    upper_bound=1.0,
)
_TAKEOVER = flags.DEFINE_enum(
    "operator_takeover",
    D.operator_takeover,
    list(TAKEOVER_RULES),
    "When the simulated operator takes over: 'deviation' (the proposal's path "
    "strays from its intent's by the tolerance) or 'imminent' (only what would "
    "fail the trial next: envs/operator.py).",
)
_LABEL = flags.DEFINE_enum(
    "correction_label",
    D.correction_label,
    list(CORRECTION_LABELS),
    "What BC imitates where the simulated operator corrected: its intended chunk, or its executed keyboard increments.",
)
_OFFLINE = flags.DEFINE_integer(
    "offline_cycles",
    None,
    "conrft: CTA cycles of its offline Cal-QL stage on the demonstrations (default: the method's).",
    lower_bound=0,
)
_REWARD = flags.DEFINE_enum(
    "reward",
    None,
    list(REWARDS),
    "The TD target's reward: 'env' (the task's sparse success) or 'progress' (robo_dopamine's "
    "dense change in a progress model fitted on one demonstration; default: the method's).",
)
_SEED = flags.DEFINE_integer("seed", D.seed, "Random seed.")
_STAGE1_FROM = flags.DEFINE_string(
    "stage1_from",
    None,
    "Start from this run's Stage I (its checkpoint and "
    "evaluation) instead of training one: a control arm refines the same policy.",
)


def main(argv):
    del argv
    quiet_library_logs()
    tc = TrainConfig(
        task=_TASK.value,
        preset=_PRESET.value,
        method=_METHOD.value,
        ablation=_ABLATION.value,
        robot_minutes=_MINUTES.value,
        demos=_DEMOS.value,
        num_demos=_NUM_DEMOS.value,
        il_steps=_IL_STEPS.value,
        il_batch=_IL_BATCH.value,
        il_lr=_IL_LR.value,
        il_warmup=_IL_WARMUP.value,
        batch=_BATCH.value,
        actor_lr=_ACTOR_LR.value,
        warmup_steps=_WARMUP.value,
        updates_per_robot_s="method" if _PACE.value is None else (_PACE.value or None),
        lockstep=_LOCKSTEP.value,
        lockstep_lag=_LAG.value,
        eval_trials=_TRIALS.value,
        num_robots=_ROBOTS.value,
        num_actors=_ACTORS.value,
        max_decisions=_MAX_DECISIONS.value,
        obs=_OBS.value,
        image_shift=_SHIFT.value,
        image_size=_IMAGE_SIZE.value,
        executed_steps=_HE.value,
        action_frame=_FRAME.value,
        action_power=_POWER.value,
        correction_label=_LABEL.value,
        operator_takeover=_TAKEOVER.value,
        offline_cycles=_OFFLINE.value,
        reward=_REWARD.value,
        seed=_SEED.value,
        stage1_from=_STAGE1_FROM.value,
    )
    print(json.dumps(train(_OUT.value, tc, ray_address=_RAY.value), indent=1))


if __name__ == "__main__":
    cli.run(main)
