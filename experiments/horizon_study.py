"""The action-horizon study: Stage-I policies at executed horizons H_e, success and relative RMSE.

    python -m experiments.horizon_study --out=runs/horizon                   # small preset, GPU
    python -m experiments.horizon_study --tasks=rubber_stopper_insertion --horizons=1,3 \\
        --preset=cpu --il_steps=500 --eval_trials=5 --out=runs/horizon_cpu    # a quick CPU look

Resumable: rerun the same command. Writes <out>/horizon.json and horizon.csv (experiments/horizon.py).
"""

import json

from absl import flags

from experiments import cli
from experiments.horizon import CHUNK_HORIZONS, HORIZON_TASKS, HORIZONS, horizon_study

_OUT = flags.DEFINE_string("out", None, "Study directory.", required=True)
_TASKS = flags.DEFINE_list("tasks", list(HORIZON_TASKS), "Tasks.")
_HORIZONS = flags.DEFINE_list("horizons", [str(h) for h in HORIZONS], "Executed horizons H_e.")
_CHUNK = flags.DEFINE_list(
    "chunk_horizons",
    [str(h) for h in CHUNK_HORIZONS],
    "Executed horizons of the chunk-wise delta policies (empty: none).",
)
_PRESET = flags.DEFINE_string("preset", "small", "Model preset.")
_TRIALS = flags.DEFINE_integer("eval_trials", 20, "Autonomous trials per policy.", lower_bound=1)
_IL_STEPS = flags.DEFINE_integer("il_steps", None, "Stage-I steps (default: Table II).", lower_bound=1)
_NUM_DEMOS = flags.DEFINE_integer("num_demos", None, "Demonstrations (default: Table II).", lower_bound=1)
_SEED = flags.DEFINE_integer("seed", 0, "Random seed.")


def main(argv):
    del argv

    def ints(flag):
        try:
            return [int(h) for h in flag.value]
        except ValueError:
            raise ValueError(f"--{flag.name}={','.join(flag.value)}: expected integers") from None

    rows = horizon_study(
        _OUT.value,
        _TASKS.value,
        ints(_HORIZONS),
        ints(_CHUNK),
        preset=_PRESET.value,
        eval_trials=_TRIALS.value,
        il_steps=_IL_STEPS.value,
        num_demos=_NUM_DEMOS.value,
        seed=_SEED.value,
    )
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    cli.run(main)
