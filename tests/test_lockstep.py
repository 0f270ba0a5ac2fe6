"""Two-sided pacing (issue 11): robot time and learner updates advance in lockstep.

No wall-clock races: the actor-side gate is driven by events (a published version, the
learner's ready marker); the only timeout used bounds a wait that must *not* return.
"""

import threading

import numpy as np
import pytest

from stream.buffers import ExperienceLog
from stream.layout import RunLayout
from stream.learner_loop import LockstepGate, StreamConfig, paced_updates, robot_steps_of
from stream.policy import PolicyVersion


class _Subscriber:
    """The actor's subscriber as the gate sees it: (PolicyVersion, params); ``version`` is the step."""

    def __init__(self, version=None):
        self.version = version

    def active(self):
        return None if self.version is None else (PolicyVersion(0, self.version), None)


def _episode(log: ExperienceLog, n_exec):
    log.write({"ctx_id": np.arange(len(n_exec)), "n_exec": np.asarray(n_exec, np.float32)})


def test_paced_updates_count_robot_time_but_not_preloaded_demos():
    sc = StreamConfig(updates_per_robot_s=2.0, unpaced_episodes=2)
    ep = {"ctx_id": np.arange(4), "n_exec": np.array([3.0, 3.0, 3.0, 1.0])}
    assert robot_steps_of(0, ep, sc) == 0.0 and robot_steps_of(1, ep, sc) == 0.0
    assert robot_steps_of(2, ep, sc) == 10.0
    assert paced_updates(sc, 15.0) == 2 and paced_updates(sc, 16.0) == 3  # ceil(2 * 16 / 15)
    with pytest.raises(ValueError, match="lockstep"):
        StreamConfig(lockstep=True)


def test_gate_waits_for_the_learner_version_of_committed_time(tmp_path):
    run = str(tmp_path)
    sc = StreamConfig(updates_per_robot_s=3.0, lockstep=True, unpaced_episodes=1)
    log = ExperienceLog(run)
    _episode(log, [3.0] * 10)  # a preloaded demonstration: no robot time
    _episode(log, [3.0] * 10)  # 30 control periods = 2 robot s -> 6 updates
    sub, stop = _Subscriber(version=0), threading.Event()
    gate = LockstepGate(run, sc, sub, stop)
    gate.wait()  # the learner is not updating yet (no ready marker): the actor goes on
    assert gate.robot_steps == 30.0
    open(RunLayout(run).learner_ready, "w").close()
    done = threading.Event()
    th = threading.Thread(target=lambda: (gate.wait(), done.set()), daemon=True)
    th.start()
    th.join(0.3)
    assert not done.is_set()  # version 0 < 6: still waiting
    sub.version = 6
    th.join(30)
    assert done.is_set()
    _episode(log, [3.0] * 5)  # +15 periods -> 9 updates in all
    sub.version = 8
    th = threading.Thread(target=lambda: gate.wait(), daemon=True)
    th.start()
    th.join(0.3)
    assert th.is_alive()
    stop.set()  # a stopping actor is never held
    th.join(30)
    assert not th.is_alive() and gate.robot_steps == 45.0


def test_gate_holds_the_actor_through_the_learners_warm_up_once_the_data_can_start_it(tmp_path):
    """However long the learner takes to compile and warm up, the Stage-I policy acts only until
    the committed episodes can start the learner (Algorithm 1: |R| >= B and |C| >= B)."""
    run = str(tmp_path)
    sc = StreamConfig(batch=8, updates_per_robot_s=3.0, lockstep=True)
    log = ExperienceLog(run)
    c = np.zeros(10, np.float32)
    c[:5] = 1.0
    log.write({"ctx_id": np.arange(10), "n_exec": np.full(10, 3.0, np.float32), "c": c})
    sub, stop = _Subscriber(version=0), threading.Event()
    gate = LockstepGate(run, sc, sub, stop)
    gate.wait()  # 10 transitions but 5 corrections < B = 8: the learner cannot start, the actor goes on
    assert (gate.transitions, gate.corrections) == (10, 5)
    log.write({"ctx_id": np.arange(4), "n_exec": np.full(4, 3.0, np.float32), "c": np.ones(4, np.float32)})
    th = threading.Thread(target=gate.wait, daemon=True)
    th.start()
    th.join(0.3)
    assert th.is_alive()  # 9 corrections: the learner can start, and has not said it is ready
    open(RunLayout(run).learner_ready, "w").close()
    sub.version = paced_updates(sc, 42.0)  # the version for all 14 committed control periods x 3
    th.join(30)
    assert not th.is_alive() and gate.robot_steps == 42.0
