"""Wall seconds per summed robot minute at N simulated robots per actor: the actor alone and the
whole Stage-II loop, with the learner's share (experiments/robots_bench.py says how).

    python -m experiments.bench_robots --task=rubber_stopper_insertion --preset=small --num_robots=1,4,16,64,256

It prepares (or reuses) a Stage-II run directory under --out with a short Stage I (the policy's
quality does not matter to the timing), then times each N on copies of it, and writes <out>/bench.json after each N.
"""

import json
import os

from absl import flags

from acob.atomic import atomic_write
from acob.config import PRESETS
from experiments import cli
from experiments.layout import TrainLayout
from experiments.logs import quiet_library_logs
from experiments.pipeline import TrainConfig, train
from experiments.robots_bench import bench_robots

_TASK = flags.DEFINE_string("task", "rubber_stopper_insertion", "Task name (envs.TASKS).")
_PRESET = flags.DEFINE_enum("preset", "cpu", sorted(PRESETS), "Model preset.")
_ROBOTS = flags.DEFINE_list("num_robots", ["1", "2", "4", "8"], "Robots per actor to time.")
_EPISODES = flags.DEFINE_integer("episodes_per_robot", 2, "Timed episodes per robot at each N.", lower_bound=1)
_DEMOS = flags.DEFINE_string("demos", "demos/rsi80", "Demonstrations (the run's norm stats and preloaded data).")
_MAX_DECISIONS = flags.DEFINE_integer("max_decisions", 40, "Episode cap in decisions.", lower_bound=1)
_LOOP = flags.DEFINE_bool("loop", True, "Also time the whole Stage-II loop (actor and learner).")
_LAG = flags.DEFINE_integer(
    "lag_per_robot",
    0,
    "Time the loop with pipelined lockstep, a lag of this many episodes per robot (0: plain lockstep).",
    lower_bound=0,
)
_OUT = flags.DEFINE_string("out", "runs/bench_robots", "Work directory.")


def main(argv):
    del argv
    quiet_library_logs()
    robots = [int(n) for n in _ROBOTS.value]
    if any(n < 1 for n in robots):
        raise ValueError(f"--num_robots must be positive integers, got {_ROBOTS.value}")
    prep = os.path.join(_OUT.value, "prepared")
    train(
        prep,
        TrainConfig(
            task=_TASK.value,
            preset=_PRESET.value,
            robot_minutes=0.0,
            demos=_DEMOS.value,
            il_steps=20,
            eval_trials=0,
            max_decisions=_MAX_DECISIONS.value,
        ),
    )

    def write(rows):  # after each N, so that a run cut short keeps the rows it made
        doc = {"task": _TASK.value, "preset": _PRESET.value, "rows": rows}
        atomic_write(os.path.join(_OUT.value, "bench.json"), json.dumps(doc, indent=1))
        return doc

    res = bench_robots(
        TrainLayout(prep).stream,
        robots,
        episodes_per_robot=_EPISODES.value,
        work=os.path.join(_OUT.value, "work"),
        loop=_LOOP.value,
        lag_per_robot=_LAG.value,
        on_row=write,
    )
    print(json.dumps(write(res), indent=1), flush=True)


if __name__ == "__main__":
    cli.run(main)
