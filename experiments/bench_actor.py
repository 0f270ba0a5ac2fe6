"""Actor latency: prefix encoding and 10-step sampling for one observation (2 and 3 cameras), and
policy refresh (publish -> active) of the LoRA subspace against a full-model sync.

    python -m experiments.bench_actor --preset=pi05
    python -m experiments.bench_actor --preset=pi05 --cameras=2 --variants=base,fused+cudnn --profile
"""

import json

from absl import flags

from experiments import cli
from stream.bench import bench_actor

_PRESET = flags.DEFINE_string("preset", "pi05", "Model preset.")
_ITERS = flags.DEFINE_integer("iters", 50, "Timed inferences per configuration.")
_CAMERAS = flags.DEFINE_list("cameras", ["2", "3"], "Camera slots to time.")
_VARIANTS = flags.DEFINE_list(
    "variants",
    ["default"],
    "Decode builds side by side (acob.bench.variant_configs: "
    "'default', 'base', or '+'-joined tokens such as fused+cudnn).",
)
_PROFILE = flags.DEFINE_bool("profile", False, "Add a kernel summary of five traced inferences.")


def main(argv):
    del argv
    print(
        json.dumps(
            bench_actor(
                _PRESET.value,
                iters=_ITERS.value,
                cameras=tuple(int(c) for c in _CAMERAS.value),
                variants=tuple(_VARIANTS.value),
                profile=_PROFILE.value,
            )
        ),
        flush=True,
    )


if __name__ == "__main__":
    cli.run(main)
