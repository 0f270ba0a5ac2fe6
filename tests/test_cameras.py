"""The cameras see the task: pixel shares from MuJoCo's segmentation rendering at 64 px.

At reset, every task's wrist camera shows little of its own gripper and the external camera
shows the task's objects and the end effector (in view: a vial is two pixels at 64 px). The
critical phase (the scripted expert three decisions before its episode ends: the wrist frame
shows the object and its target) is checked in each task's env test, on the episode of its
half-tolerance expert test (tests/camera_checks.py).
"""

import numpy as np
import pytest

import envs
from envs.cameras import camera_report

SIZE = 64
IMPLEMENTED = []
for _t in envs.TASKS:
    try:
        envs.make(_t)
        IMPLEMENTED.append(_t)
    except NotImplementedError:
        pass


@pytest.mark.parametrize("task", IMPLEMENTED)
def test_cameras_at_reset_show_the_task_not_the_gripper(task):
    env = envs.make(task, image_size=SIZE)
    import jax

    rep = camera_report(env, env.jit_reset(jax.random.key(0)))
    wrist = [c for c in env.scene.cameras if c.endswith("wrist_cam")]
    assert wrist and "external" in rep
    for c in wrist:
        sh = rep[c]["shares"]
        assert sh["gripper"] <= 0.25, (c, sh)                      # was 55-60% (the housing)
        assert rep[c]["bodies"].get("world", 0.0) > 0.3, (c, sh)    # the table and what is ahead
    # At 64 px a lab camera 0.7 m away resolves a vial or a pipette as a couple of pixels (the
    # wrist camera is the one that resolves them); each must at least be in view.
    ext = rep["external"]["shares"]
    assert ext["object"] > 0 and ext["target"] > 0 and ext["gripper"] > 0.01, ext
    img = np.asarray(rep["external"]["rgb"], float)
    assert img.mean() > 60                                           # lit, no black frame

