"""The camera pixel checks the env tests share (MuJoCo segmentation at 64 px), at reset and at
the critical phase.

Each task's half-tolerance expert test runs its episode through ``envs.cameras.expert_episode``
(the episode ``envs.rollout`` would run) and hands it here, so the checks cost two renders, not
an episode or a compile of their own. Measured shares at 64 px are in docs/figures/cameras.jsonl.
"""

import numpy as np

from envs.cameras import CRITICAL_BEFORE_END, camera_report

SIZE = 64
SHARE = 0.02  # the bar: object and target each >= 2% of a wrist frame
GRIPPER = 0.25  # the gripper's own geoms cover at most this much of any wrist frame
# Held tools seen end-on through the jaws: the dropper's glass tube and the pipette's nozzle are
# 3-5 mm across and cover 0.8-0.9% (about 35 pixels) of the 64 px wrist frame while they enter
# the neck or the tip; the targets around them cover 9-15%.
# The pipette of the transfer task hangs 130 mm below the pinch: its 3 mm tip covers 0.42% (17
# pixels) of the wrist frame in every phase, the tubes around it 3-5% as it enters the target.
THIN_OBJECT = {"bulb_dropper_transfer": 0.006, "pipette_tip_attachment": 0.006, "pipette_transfer_and_ejection": 0.004}


def last_critical(env, episode):
    """The episode's last state in a critical phase of the operator's view (for a task whose episode
    ends past its critical phase, as the pipette transfer's ends with the tip's ejection)."""
    crit = [st for st in episode.states if bool(env.operator_view(st.data, st.info)["critical"])]
    assert crit, "the expert's episode never entered a critical phase"
    return crit[-1]


def assert_cameras_see_the_task(env, episode, before_end: int = CRITICAL_BEFORE_END, state=None) -> dict:
    """Both checks below on one expert episode; returns the critical phase's wrist shares."""
    assert_cameras_at_reset(env, episode)
    return assert_wrist_sees_the_task(env, episode, before_end, state)


def assert_cameras_at_reset(env, episode) -> None:
    """At reset each wrist frame shows little of its own gripper and mostly the table and what
    is ahead; the external frame shows the task's objects and the end effector, lit. At 64 px a
    lab camera 0.7 m away resolves a vial or a pipette as a couple of pixels (the wrist camera is
    the one that resolves them); each must at least be in view."""
    rep = camera_report(env, episode.reset, size=SIZE)
    wrist = [c for c in env.scene.cameras if c.endswith("wrist_cam")]
    assert wrist and "external" in rep
    for c in wrist:
        sh = rep[c]["shares"]
        assert sh["gripper"] <= GRIPPER, (c, sh)  # was 55-60% (the housing)
        assert rep[c]["bodies"].get("world", 0.0) > 0.3, (c, sh)  # the table and what is ahead
    ext = rep["external"]["shares"]
    assert ext["object"] > 0 and ext["target"] > 0 and ext["gripper"] > 0.01, ext
    assert np.asarray(rep["external"]["rgb"], float).mean() > 60  # lit, no black frame


def assert_wrist_sees_the_task(env, episode, before_end: int = CRITICAL_BEFORE_END, state=None) -> dict:
    """``before_end`` decisions before the expert's episode ends (or at ``state``), some wrist camera
    shows the object and its target (each at least its share) and no wrist camera is mostly gripper."""
    rep = camera_report(env, episode.critical(before_end) if state is None else state, size=SIZE)
    wrists = {c: r["shares"] for c, r in rep.items() if c.endswith("wrist_cam")}
    assert wrists, list(rep)
    lo = THIN_OBJECT.get(env.name, SHARE)
    assert any(sh["object"] >= lo and sh["target"] >= SHARE for sh in wrists.values()), wrists
    assert all(sh["gripper"] <= GRIPPER for sh in wrists.values()), wrists
    return wrists
