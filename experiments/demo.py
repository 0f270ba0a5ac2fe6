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
_NUM_DEMOS = flags.DEFINE_integer("num_demos", 80, "Stage-I demonstrations (the shipped directory holds 80).")
_IL_STEPS = flags.DEFINE_integer("il_steps", 1000, "Stage-I steps.")
_IL_LR = flags.DEFINE_float("il_lr", 3e-3, "Stage-I peak learning rate.")
_MINUTES = flags.DEFINE_float("robot_minutes", 2.0, "Stage-II budget in simulated robot minutes.")
_TRIALS = flags.DEFINE_integer("trials", 20, "Autonomous evaluation trials of each stage.")
_MAX_DECISIONS = flags.DEFINE_integer("max_decisions", 70, "Episode cap in decisions (the expert needs about 45).")
_PACE = flags.DEFINE_float("updates_per_robot_s", 2.0, "CTA cycles per robot second (0: unpaced).")
_SEED = flags.DEFINE_integer("seed", 0, "Random seed.")
_DEMOS = flags.DEFINE_string("demos", "demos/rsi80", "Demonstration directory (shipped for the stopper; "
                             "recorded there when missing).")
_CONTROL = flags.DEFINE_bool("control", True, "Also run the control arm: the same Stage I through the same "
                             "Stage-II loop, never updated (--method=stage1_only).")


def _rate_trend(run: str) -> str:
    """Mean per-episode intervention rate over the first and the last fifth of Stage II."""
    stream = os.path.join(run, "stream")
    rows = stage2_episodes(stream) if os.path.isdir(stream) else []
    if len(rows) < 2:
        return "n/a"
    k = max(1, len(rows) // 5)
    first, last = (float(np.mean([r["intervention_rate"] for r in part])) for part in (rows[:k], rows[-k:]))
    return f"{first:.3f} -> {last:.3f}"


def table(res: dict, control: dict | None = None, wall_s: float | None = None, out: str | None = None) -> str:
    """The demo's table: ACoB's results beside the control arm's (``control``; None: ACoB alone).
    ``out``: the demo's directory (its acob/ and control/ runs give the intervention trends)."""
    def rate(r, key, lo, hi):
        v = r.get(key)
        return "n/a" if v is None else f"{v:.2f} [{r[lo]:.2f}, {r[hi]:.2f}]"

    def num(r, key, fmt="{:.2f}"):
        return "n/a" if r is None or r.get(key) is None else fmt.format(r[key])

    c = control
    rows = [("", "acob", "control (stage1_only)" if c else ""),
            ("Stage-I success (Wilson 95%)", rate(res, "stage1_autonomous_success_rate", "stage1_wilson_low",
                                                  "stage1_wilson_high"), "(the same Stage I)" if c else ""),
            ("final success (Wilson 95%)", rate(res, "autonomous_success_rate", "wilson_low", "wilson_high"),
             rate(c, "autonomous_success_rate", "wilson_low", "wilson_high") if c else ""),
            ("paired trials: gained / lost", f"{res.get('gained_trials')} / {res.get('lost_trials')}",
             f"{c.get('gained_trials')} / {c.get('lost_trials')}" if c else ""),
            ("McNemar p (final > Stage I)", num(res, "mcnemar_p", "{:.4f}"), num(c, "mcnemar_p", "{:.4f}") if c else ""),
            ("operator completion (Stage II)", num(res, "operator_completion"), num(c, "operator_completion") if c else ""),
            ("interventions (low-level steps)", str(res["interventions"]), str(c["interventions"]) if c else ""),
            ("intervention rate (last 20 ep.)", f"{res['intervention_rate']:.3f}",
             f"{c['intervention_rate']:.3f}" if c else ""),
            ("intervention rate, first -> last 20%", _rate_trend(os.path.join(out, "acob")) if out else "n/a",
             (_rate_trend(os.path.join(out, "control")) if out else "n/a") if c else ""),
            ("robot minutes (Stage II)", f"{res['train_robot_minutes']:.2f}",
             f"{c['train_robot_minutes']:.2f}" if c else ""),
            ("training episodes", str(res["training_episodes"]), str(c["training_episodes"]) if c else ""),
            ("trials per evaluation", str(res["trials"]), str(c["trials"]) if c else "")]
    if wall_s is not None:
        rows.append(("wall time (this command)", f"{wall_s / 60:.1f} min", ""))
    w = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    head = f"{res['task']} / {res['preset']}"
    lines = [f"{k:<{w}}  {a:<{w1}}  {b}".rstrip() for k, a, b in rows]
    return "\n".join([head, "-" * max(len(x) for x in lines)] + lines)


def main(argv):
    del argv
    quiet_library_logs()
    t0 = time.perf_counter()
    demos = _DEMOS.value or os.path.join(_OUT.value, "demos")
    tc = TrainConfig(task=_TASK.value, preset=_PRESET.value, robot_minutes=_MINUTES.value, demos=demos,
                     num_demos=_NUM_DEMOS.value, il_steps=_IL_STEPS.value, il_lr=_IL_LR.value,
                     eval_trials=_TRIALS.value, max_decisions=_MAX_DECISIONS.value,
                     updates_per_robot_s=_PACE.value or None, seed=_SEED.value)
    # Shipped demonstrations are used as they are; missing ones are recorded (the same seed).
    collect_demos(_TASK.value, demos, _NUM_DEMOS.value, seed=_SEED.value + DEMO_SEED, env_overrides=tc.env_overrides)
    acob_dir, control_dir = os.path.join(_OUT.value, "acob"), os.path.join(_OUT.value, "control")
    res = train(acob_dir, tc)
    control = None
    if _CONTROL.value:  # the same Stage I through the same Stage-II loop, never updated
        control = train(control_dir, dataclasses.replace(tc, method="stage1_only", stage1_from=acob_dir))
    plot = plot_training(acob_dir, os.path.join(_OUT.value, "training.png"),
                         control=control_dir if control is not None else None)
    print()
    print(table(res, control, time.perf_counter() - t0, out=_OUT.value))
    print(f"plot: {plot}")


if __name__ == "__main__":
    cli.run(main)
