"""Scripted-expert demonstrations for one task (stream/demos.py format, with openpi-style norm stats).

    python -m experiments.collect_demos --task=rubber_stopper_insertion --episodes=80 --out=demos/rsi
    python -m experiments.collect_demos --task=rubber_stopper_insertion --render --image_size=64 --out=demos/rsi_img

The default count is the task's Stage-I demonstrations in Table II. Rerunning
adds to an existing directory until it holds that many successful episodes.
"""

from absl import flags

from experiments import cli
from experiments.logs import quiet_library_logs
from experiments.pipeline import collect_demos
from stream.collect import DEFAULT_DART_NOISE

_TASK = flags.DEFINE_string("task", "rubber_stopper_insertion", "Task name (envs.TASKS).")
_EPISODES = flags.DEFINE_integer(
    "episodes", None, "Successful demonstrations to record (default: Table II).", lower_bound=1
)
_OUT = flags.DEFINE_string("out", None, "Output directory.", required=True)
_SEED = flags.DEFINE_integer("seed", 0, "Random seed of the resets.")
_RENDER = flags.DEFINE_bool("render", False, "Also store every camera's image at every step.")
_IMAGE_SIZE = flags.DEFINE_integer(
    "image_size", 224, "Rendered image side (the model preset's image_size).", lower_bound=1
)
_LATERAL = flags.DEFINE_float("lateral_error_m", 0.0, "Lateral alignment error of the expert (m).")
_NUM_ENVS = flags.DEFINE_integer(
    "num_envs", 1, "Attempts recorded side by side in one batched env call (many on an accelerator).", lower_bound=1
)
_NOISE = flags.DEFINE_float(
    "noise",
    DEFAULT_DART_NOISE,
    "DART noise: executed commands get Gaussian noise of "
    "this share of each step's motion; the clean expert action is the label (0: none).",
)


def main(argv):
    del argv
    quiet_library_logs()
    collect_demos(
        _TASK.value,
        _OUT.value,
        _EPISODES.value,
        seed=_SEED.value,
        lateral_error_m=_LATERAL.value,
        render=_RENDER.value,
        image_size=_IMAGE_SIZE.value,
        noise=_NOISE.value,
        num_envs=_NUM_ENVS.value,
    )


if __name__ == "__main__":
    cli.run(main)
