"""Autonomous trials (no intervention) of a trained run's final policy; updates results.json.

    python -m experiments.evaluate --run=runs/rsi_acob --trials=20 [--num_robots=4] [--video=2]

Prints the success rate with its two-sided Wilson 95% interval and the mean
successful-trial time. ``--video=N`` saves every camera's frames of the first
N trials as uint8 arrays in <run>/videos/trial_XXX.npz.
"""

import json

from absl import flags

from experiments import cli
from experiments.logs import quiet_library_logs
from experiments.pipeline import evaluate_run

_RUN = flags.DEFINE_string("run", None, "Run directory of experiments.train.", required=True)
_TRIALS = flags.DEFINE_integer("trials", 20, "Autonomous trials.", lower_bound=1)
_SEED = flags.DEFINE_integer(
    "seed",
    None,
    "Seed of the trial resets (default: the run's seed + 1, the Stage-I evaluation's, so the two are paired).",
)
_ROBOTS = flags.DEFINE_integer(
    "num_robots",
    None,
    "Trials side by side, one batched policy call per decision "
    "(default: the run's robots); the same trials and resets at any number.",
    lower_bound=1,
)
_VIDEO = flags.DEFINE_integer("video", 0, "Record the first N trials' camera frames.", lower_bound=0)


def main(argv):
    del argv
    quiet_library_logs()
    print(
        json.dumps(
            evaluate_run(_RUN.value, _TRIALS.value, seed=_SEED.value, video=_VIDEO.value, num_robots=_ROBOTS.value),
            indent=1,
        )
    )


if __name__ == "__main__":
    cli.run(main)
