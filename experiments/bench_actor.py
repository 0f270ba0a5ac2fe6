"""Actor latency: prefix encoding and 10-step sampling for one observation (2 and 3 cameras), and
policy refresh (publish -> active) of the LoRA subspace against a full-model sync.

    python -m experiments.bench_actor --preset=pi05
"""

import json

from absl import flags

from experiments import cli

from stream.bench import bench_actor

_PRESET = flags.DEFINE_string("preset", "pi05", "Model preset.")
_ITERS = flags.DEFINE_integer("iters", 50, "Timed inferences per configuration.")


def main(argv):
    del argv
    print(json.dumps(bench_actor(_PRESET.value, iters=_ITERS.value)), flush=True)


if __name__ == "__main__":
    cli.run(main)
