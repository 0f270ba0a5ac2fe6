"""The main job: collect, train (Stage I + Stage II) and evaluate one task, then print the table.

    python -m experiments.demo                      # rubber_stopper_insertion, tiny preset, CPU-sized
    python -m experiments.demo --robot_minutes=45 --num_demos=80 --il_steps=5000 --preset=small

The defaults fit about 15 minutes on two CPU cores; Table II's budgets are the
flags above. Rerunning continues the same run directory.
"""

import os

from absl import app, flags

from acob.config import PRESETS

from experiments.logs import quiet_library_logs
from experiments.pipeline import TrainConfig, collect_demos, train

_TASK = flags.DEFINE_string("task", "rubber_stopper_insertion", "Task name (envs.TASKS).")
_PRESET = flags.DEFINE_enum("preset", "tiny", sorted(PRESETS), "Model preset.")
_OUT = flags.DEFINE_string("out", "runs/demo", "Run directory.")
_NUM_DEMOS = flags.DEFINE_integer("num_demos", 16, "Stage-I demonstrations.")
_IL_STEPS = flags.DEFINE_integer("il_steps", 1500, "Stage-I steps.")
_MINUTES = flags.DEFINE_float("robot_minutes", 3.0, "Stage-II budget in simulated robot minutes.")
_TRIALS = flags.DEFINE_integer("trials", 6, "Autonomous evaluation trials of each stage.")
_PACE = flags.DEFINE_float("updates_per_robot_s", 4.0, "CTA cycles per robot second (0: unpaced).")
_SEED = flags.DEFINE_integer("seed", 0, "Random seed.")


def table(res: dict) -> str:
    def rate(key, lo, hi):
        v = res.get(key)
        return "n/a" if v is None else f"{v:.2f} [{res[lo]:.2f}, {res[hi]:.2f}]"
    rows = [("Stage-I success (Wilson 95%)", rate("stage1_autonomous_success_rate", "stage1_wilson_low",
                                                 "stage1_wilson_high")),
            ("Stage-II success (Wilson 95%)", rate("autonomous_success_rate", "wilson_low", "wilson_high")),
            ("interventions (low-level steps)", str(res["interventions"])),
            ("intervention rate (last 20 ep.)", f"{res['intervention_rate']:.3f}"),
            ("robot minutes (Stage II)", f"{res['train_robot_minutes']:.2f}"),
            ("training episodes", str(res["training_episodes"])),
            ("trials per evaluation", str(res["trials"]))]
    w = max(len(r[0]) for r in rows)
    head = f"{res['task']} / {res['method']} / {res['preset']}"
    return "\n".join([head, "-" * max(len(head), w + 24)] + [f"{k:<{w}}  {v}" for k, v in rows])


def main(argv):
    del argv
    quiet_library_logs()
    demos = os.path.join(_OUT.value, "demos")
    collect_demos(_TASK.value, demos, _NUM_DEMOS.value, seed=_SEED.value + 7919)
    tc = TrainConfig(task=_TASK.value, preset=_PRESET.value, robot_minutes=_MINUTES.value, demos=demos,
                     num_demos=_NUM_DEMOS.value, il_steps=_IL_STEPS.value, eval_trials=_TRIALS.value,
                     updates_per_robot_s=_PACE.value or None, seed=_SEED.value)
    res = train(_OUT.value, tc)
    print()
    print(table(res))


if __name__ == "__main__":
    app.run(main)
