"""The main job: collect, train (Stage I + Stage II) and evaluate one task, then print the table.

    python -m experiments.demo                      # rubber_stopper_insertion, cpu preset, CPU-sized
    python -m experiments.demo --robot_minutes=45 --num_demos=80 --il_steps=5000 --preset=small

The defaults fit about 15 minutes on two CPU cores; Table II's budgets are the
flags above. Rerunning continues the same run directory.
"""

import os
import time

import numpy as np
from absl import flags

from experiments import cli

from acob.config import PRESETS

from experiments.logs import quiet_library_logs
from experiments.analysis import plot_training
from experiments.pipeline import DEMO_SEED, TrainConfig, collect_demos, stage2_episodes, train

_TASK = flags.DEFINE_string("task", "rubber_stopper_insertion", "Task name (envs.TASKS).")
_PRESET = flags.DEFINE_enum("preset", "cpu", sorted(PRESETS), "Model preset.")
_OUT = flags.DEFINE_string("out", "runs/demo", "Run directory.")
_NUM_DEMOS = flags.DEFINE_integer("num_demos", 12, "Stage-I demonstrations.")
_IL_STEPS = flags.DEFINE_integer("il_steps", 1000, "Stage-I steps.")
_IL_LR = flags.DEFINE_float("il_lr", 3e-3, "Stage-I peak learning rate.")
_MINUTES = flags.DEFINE_float("robot_minutes", 2.0, "Stage-II budget in simulated robot minutes.")
_TRIALS = flags.DEFINE_integer("trials", 20, "Autonomous evaluation trials of each stage.")
_MAX_DECISIONS = flags.DEFINE_integer("max_decisions", 70, "Episode cap in decisions (the expert needs about 45).")
_PACE = flags.DEFINE_float("updates_per_robot_s", 2.0, "CTA cycles per robot second (0: unpaced).")
_SEED = flags.DEFINE_integer("seed", 0, "Random seed.")


def _rate_trend(res: dict) -> str:
    """Mean per-episode intervention rate over the first and the last fifth of Stage II."""
    rows = stage2_episodes(os.path.join(_OUT.value, "stream")) if os.path.isdir(os.path.join(_OUT.value, "stream")) else []
    if len(rows) < 2:
        return "n/a"
    k = max(1, len(rows) // 5)
    first, last = (float(np.mean([r["intervention_rate"] for r in part])) for part in (rows[:k], rows[-k:]))
    return f"{first:.3f} -> {last:.3f}"


def table(res: dict, wall_s: float | None = None) -> str:
    def rate(key, lo, hi):
        v = res.get(key)
        return "n/a" if v is None else f"{v:.2f} [{res[lo]:.2f}, {res[hi]:.2f}]"
    rows = [("Stage-I success (Wilson 95%)", rate("stage1_autonomous_success_rate", "stage1_wilson_low",
                                                 "stage1_wilson_high")),
            ("Stage-II success (Wilson 95%)", rate("autonomous_success_rate", "wilson_low", "wilson_high")),
            ("interventions (low-level steps)", str(res["interventions"])),
            ("intervention rate (last 20 ep.)", f"{res['intervention_rate']:.3f}"),
            ("operator completion (Stage II)", "n/a" if res.get("operator_completion") is None
             else f"{res['operator_completion']:.2f}"),
            ("robot minutes (Stage II)", f"{res['train_robot_minutes']:.2f}"),
            ("training episodes", str(res["training_episodes"])),
            ("trials per evaluation", str(res["trials"]))]
    rows += [("intervention rate, first -> last 20%", _rate_trend(res))]
    if wall_s is not None:
        rows.append(("wall time (this command)", f"{wall_s / 60:.1f} min"))
    w = max(len(r[0]) for r in rows)
    head = f"{res['task']} / {res['method']} / {res['preset']}"
    return "\n".join([head, "-" * max(len(head), w + 24)] + [f"{k:<{w}}  {v}" for k, v in rows])


def main(argv):
    del argv
    quiet_library_logs()
    t0 = time.perf_counter()
    demos = os.path.join(_OUT.value, "demos")
    tc = TrainConfig(task=_TASK.value, preset=_PRESET.value, robot_minutes=_MINUTES.value, demos=demos,
                     num_demos=_NUM_DEMOS.value, il_steps=_IL_STEPS.value, il_lr=_IL_LR.value,
                     eval_trials=_TRIALS.value, max_decisions=_MAX_DECISIONS.value,
                     updates_per_robot_s=_PACE.value or None, seed=_SEED.value)
    collect_demos(_TASK.value, demos, _NUM_DEMOS.value, seed=_SEED.value + DEMO_SEED, env_overrides=tc.env_overrides)
    res = train(_OUT.value, tc)
    plot = plot_training(_OUT.value, os.path.join(_OUT.value, "training.png"))
    print()
    print(table(res, time.perf_counter() - t0))
    print(f"plot: {plot}")


if __name__ == "__main__":
    cli.run(main)
