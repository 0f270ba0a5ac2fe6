"""Learner compute throughput per mode (device-resident batches); one JSON line per mode.

python -m experiments.bench_learner --preset=pi05 --batch=32 --horizon=10 --modes=acob_stream,no_kv_cache
python -m experiments.bench_learner --preset=pi05 --modes=acob_stream --variants=base,fused+shared --profile=all
"""

import json

from absl import flags

from acob.bench import bench_learner
from experiments import cli

_PRESET = flags.DEFINE_string("preset", "pi05", "Model preset.")
_BATCH = flags.DEFINE_integer("batch", 32, "Global batch B.")
_HORIZON = flags.DEFINE_integer("horizon", 10, "Action chunk H.")
_MODES = flags.DEFINE_list("modes", ["acob_stream", "no_kv_cache"], "acob_stream and/or no_kv_cache.")
_ITERS = flags.DEFINE_integer("iters", 10, "Timed calls per measurement.")
_CAMERAS = flags.DEFINE_integer("cameras", 2, "Camera slots in the prefix.")
_IMAGES = flags.DEFINE_bool("images", True, "Image prefix (else privileged tokens).")
_REMAT = flags.DEFINE_enum("remat", "preset", ["preset", "true", "false"], "Rematerialise expert layers.")
_VARIANTS = flags.DEFINE_list(
    "variants",
    ["default"],
    "Cycle builds to compare side by side: 'default', or "
    "'base' / '+'-joined tokens of acob.bench.VARIANT_TOKENS (e.g. fused+shared+cudnn).",
)
_PROFILE = flags.DEFINE_list(
    "profile", [], "Variants whose rows get a kernel summary of three traced cycles ('all' for every variant)."
)


def main(argv):
    del argv
    for row in bench_learner(
        _PRESET.value,
        batch=_BATCH.value,
        horizon=_HORIZON.value,
        modes=_MODES.value,
        iters=_ITERS.value,
        use_images=_IMAGES.value,
        num_cameras=_CAMERAS.value,
        remat=None if _REMAT.value == "preset" else _REMAT.value == "true",
        variants=_VARIANTS.value,
        profile=True if _PROFILE.value == ["all"] else tuple(_PROFILE.value),
    ):
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    cli.run(main)
