"""The main job: train (Stage I + Stage II) and evaluate one task beside its control arm, print the table.

    python -m experiments.demo                      # rubber_stopper_insertion, cpu preset, CPU-sized
    python -m experiments.demo --robot_minutes=45 --il_steps=5000 --preset=small

ACoB runs in <out>/acob; the control arm (the same Stage I through the same Stage-II loop,
never updated) in <out>/control; both are evaluated on the Stage-I evaluation's resets. The
defaults are sized for two CPU cores (their wall time is printed); Table II's budgets are the
flags above. Rerunning continues the same run directories.
"""

import dataclasses
import os
import time

from absl import flags

from acob.config import PRESETS
from experiments import cli
from experiments.analysis import demo_table, plot_training
from experiments.logs import quiet_library_logs
from experiments.pipeline import DEMO_SEED, TrainConfig, collect_demos, train

_TASK = flags.DEFINE_string("task", "rubber_stopper_insertion", "Task name (envs.TASKS).")
_PRESET = flags.DEFINE_enum("preset", "cpu", sorted(PRESETS), "Model preset.")
_OUT = flags.DEFINE_string("out", "runs/demo", "Run directory.")
_NUM_DEMOS = flags.DEFINE_integer("num_demos", 80, "Stage-I demonstrations (the shipped directory holds 80).")
_IL_STEPS = flags.DEFINE_integer("il_steps", 1000, "Stage-I steps.")
_IL_LR = flags.DEFINE_float("il_lr", 3e-3, "Stage-I peak learning rate.")
_MINUTES = flags.DEFINE_float("robot_minutes", 2.0, "Stage-II budget in simulated robot minutes.")
_TRIALS = flags.DEFINE_integer("trials", 30, "Autonomous evaluation trials of each stage (paired: the same resets).")
_MAX_DECISIONS = flags.DEFINE_integer("max_decisions", 70, "Episode cap in decisions (the expert needs about 45).")
_PACE = flags.DEFINE_float("updates_per_robot_s", 2.0, "CTA cycles per robot second (0: unpaced).")
_SEED = flags.DEFINE_integer("seed", 0, "Random seed.")
_DEMOS = flags.DEFINE_string(
    "demos", "demos/rsi80", "Demonstration directory (shipped for the stopper; recorded there when missing)."
)
_CONTROL = flags.DEFINE_bool(
    "control",
    True,
    "Also run the control arm: the same Stage I through the same Stage-II loop, never updated (--method=stage1_only).",
)


def main(argv):
    del argv
    quiet_library_logs()
    t0 = time.perf_counter()
    demos = _DEMOS.value or os.path.join(_OUT.value, "demos")
    tc = TrainConfig(
        task=_TASK.value,
        preset=_PRESET.value,
        robot_minutes=_MINUTES.value,
        demos=demos,
        num_demos=_NUM_DEMOS.value,
        il_steps=_IL_STEPS.value,
        il_lr=_IL_LR.value,
        eval_trials=_TRIALS.value,
        max_decisions=_MAX_DECISIONS.value,
        updates_per_robot_s=_PACE.value or None,
        seed=_SEED.value,
    )
    # Shipped demonstrations are used as they are; missing ones are recorded (the same seed).
    collect_demos(_TASK.value, demos, _NUM_DEMOS.value, seed=_SEED.value + DEMO_SEED, env_overrides=tc.env_overrides)
    acob_dir, control_dir = os.path.join(_OUT.value, "acob"), os.path.join(_OUT.value, "control")
    res = train(acob_dir, tc)
    control = None
    if _CONTROL.value:  # the same Stage I through the same Stage-II loop, never updated
        control = train(control_dir, dataclasses.replace(tc, method="stage1_only", stage1_from=acob_dir))
    plot = plot_training(
        acob_dir, os.path.join(_OUT.value, "training.png"), control=control_dir if control is not None else None
    )
    print()
    print(demo_table(res, control, time.perf_counter() - t0, out=_OUT.value))
    print(f"plot: {plot}")


if __name__ == "__main__":
    cli.run(main)
