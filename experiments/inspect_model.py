"""Print parameter counts per component of a preset as one JSON object.

python -m experiments.inspect_model --preset=pi05
"""

import json

from absl import flags

from acob.config import get_preset
from acob.inspect import param_counts
from experiments import cli

_PRESET = flags.DEFINE_string("preset", "tiny", "Model preset: tiny, small or pi05.")


def main(argv):
    del argv
    print(json.dumps(param_counts(get_preset(_PRESET.value))))


if __name__ == "__main__":
    cli.run(main)
