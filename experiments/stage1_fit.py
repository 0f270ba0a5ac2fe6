"""How well a run's Stage-I policy reproduces demonstrations: per-dim MSE and R^2 (model space).

    python -m experiments.stage1_fit --run=runs/rsi --demos=demos/rsi_heldout

Point ``--demos`` at demonstrations the run did not train on (another seed of
collect_demos) for the held-out fit; without it, the run's own demonstrations.
Prints JSON and writes it to ``<run>/stage1_fit_<name of the demo dir>.json``.
"""

import json

from absl import flags

from experiments import cli
from experiments.logs import quiet_library_logs
from experiments.pipeline import stage1_fit

_RUN = flags.DEFINE_string("run", None, "Training run directory (experiments.train --out).", required=True)
_DEMOS = flags.DEFINE_string("demos", None, "Demonstrations to fit (default: the run's own).")
_SAMPLES = flags.DEFINE_integer("samples", 1024, "Decision steps to sample.")


def main(argv):
    del argv
    quiet_library_logs()
    print(json.dumps(stage1_fit(_RUN.value, _DEMOS.value, max_samples=_SAMPLES.value), indent=1))


if __name__ == "__main__":
    cli.run(main)
