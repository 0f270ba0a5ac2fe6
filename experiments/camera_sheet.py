"""A contact sheet of every task's cameras at reset and at its critical phase (docs/figures/cameras.png),
with each frame's pixel shares of the task's object, target and the gripper (JSON on stdout).

    python -m experiments.camera_sheet --size=128 --out=docs/figures/cameras.png

The critical phase is the scripted expert's state ``--before_end`` decisions before its episode
ends (the object at its target, the insertion or placement under way).
"""

import json

import numpy as np
from absl import flags

import envs
from envs.cameras import CRITICAL_BEFORE_END, camera_report, expert_episode
from experiments import cli
from experiments.logs import quiet_library_logs

_SIZE = flags.DEFINE_integer("size", 128, "Image size in pixels.")
_OUT = flags.DEFINE_string("out", "docs/figures/cameras.png", "Where to save the sheet.")
_TASKS = flags.DEFINE_list("tasks", [], "Tasks (default: every implemented task).")
_BEFORE_END = flags.DEFINE_integer(
    "before_end", CRITICAL_BEFORE_END, "Critical phase: decisions before the expert's episode ends."
)
_SEED = flags.DEFINE_integer("seed", 0, "Reset seed.")


def main(argv):
    del argv
    quiet_library_logs()

    rows = []
    for task in _TASKS.value or envs.TASKS:
        try:
            env = envs.make(task, image_size=_SIZE.value)
        except NotImplementedError:
            continue
        ep = expert_episode(env, _SEED.value)
        s0, s1 = ep.reset, ep.critical(_BEFORE_END.value)
        for label, s in (("reset", s0), ("critical", s1)):
            rep = camera_report(env, s)
            rows.append((task, label, rep))
            print(
                json.dumps(
                    {
                        "task": task,
                        "phase": label,
                        **{c: {k: round(v, 4) for k, v in r["shares"].items()} for c, r in rep.items()},
                    }
                ),
                flush=True,
            )
    from PIL import Image, ImageDraw

    size = _SIZE.value
    ncam = max(len(r) for _, _, r in rows)
    sheet = Image.new("RGB", (ncam * size + 200, len(rows) * size), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (task, label, rep) in enumerate(rows):
        draw.text((4, i * size + size // 2 - 6), f"{task}\n{label}", fill="black")
        for j, r in enumerate(rep.values()):
            sheet.paste(Image.fromarray(np.asarray(r["rgb"])), (200 + j * size, i * size))
    sheet.save(_OUT.value)
    print(f"saved {_OUT.value}")


if __name__ == "__main__":
    cli.run(main)
