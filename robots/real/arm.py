"""A real arm behind the simulator's interface: Eq. 21 state, Eq. 22 deltas, the same safety layer
(``robots.interface.SafeCommander``) and the same controller laws (``robots.control``, Eqs. 19-20).

A driver (``robots/real/ur.py``, ``robots/real/franka.py``) knows its vendor API only: it reads
the arm (``ArmReading``, base-frame axes), computes one servo tick's command from a pose target
with the controller law the simulator uses, and sends it. ``RealArm`` does the rest:

- every action chunk passes ``SafeCommander.targets`` before anything moves (a malformed or
  out-of-limits action raises ``UnsafeCommand`` and nothing is sent);
- a servo thread runs the driver's loop at its own rate (UR 500 Hz, FR3 1 kHz) towards the
  current target, also while the policy thinks between decisions (a torque loop must not pause,
  and a force-mode wrench must not go stale); each control period is a count of ticks (the
  vendor's period timer paces them), not a wall-clock wait;
- each tick checks the measured wrist wrench (``SafeCommander.monitor``) and the vendor's
  protective stop: either stops motion (the driver's ``hold``), latches, and the next
  ``execute`` raises ``ForceStop`` / ``ProtectiveStop`` until ``recover()``;
- any exit (an exception, ``close``, Ctrl-C) ends the vendor's control mode (``hold``).

``dry_run`` (the default of ``experiments.robot``): the driver connects read-only, and each
control period's command is computed from the live reading and logged instead of sent.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import NamedTuple, Protocol

import numpy as np

from robots.interface import (
    ForceStop,
    Representation,
    SafeCommander,
    SafetyLimits,
    TcpState,
    UnsafeCommand,
    state_vector,
)

__all__ = ["ArmReading", "ArmDriver", "ProtectiveStop", "RealArm", "run_episode"]


class ProtectiveStop(UnsafeCommand):
    """The robot's own controller stopped it (a protective stop, a reflex, a control exception)."""


class ArmReading(NamedTuple):
    """One reading of a real arm, base-frame axes: TCP state (J where the driver has it), the
    external wrench at the wrist (force N, torque N m, tared), joints, commanded gripper/hand."""

    tcp: TcpState
    force: np.ndarray
    torque: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    gripper: np.ndarray


class ArmDriver(Protocol):
    rate_hz: float  # servo ticks per second
    dry_run: bool  # connected read-only

    def read(self) -> ArmReading: ...
    def command(self, p_des, R_des, reading: ArmReading): ...  # one tick's command (Eq. 19 or 20)
    def send(self, command) -> None: ...  # raises ProtectiveStop when the robot refuses it
    def begin_tick(self): ...
    def end_tick(self, t) -> None: ...  # waits out the tick (the vendor's period timer)
    def set_gripper(self, g: np.ndarray) -> None: ...
    def protective_stopped(self) -> bool: ...
    def zero_wrench(self) -> None: ...
    def hold(self) -> None: ...  # leave the control mode; the robot keeps its pose
    def recover(self) -> None: ...
    def close(self) -> None: ...


class RealArm:
    """One real arm with the simulator's representation (``rep``) and safety ``limits``."""

    def __init__(
        self,
        driver: ArmDriver,
        *,
        rep: Representation = Representation(),
        limits: SafetyLimits = SafetyLimits(),
        log: Callable[[str], None] = print,
    ):
        self.driver, self.rep, self.log = driver, rep, log
        self.commander = SafeCommander(rep, limits)
        # A control period is a whole number of servo ticks: 33 at UR's 500 Hz (66 ms, the
        # simulator's 33 physics substeps of 2 ms), 67 at the FR3's 1 kHz.
        self.ticks_per_period = max(1, round(driver.rate_hz / rep.control_hz))
        self.dry_run = bool(driver.dry_run)
        self._p0 = self._R0 = None
        self._target = None  # (p, R) the servo loop tracks
        self._cond = threading.Condition()
        self._ticks = 0
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_reading: ArmReading | None = None

    # -- episode -----------------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Tare the wrist sensor, take the present pose as the episode start (x_rel's reference)
        and the target, start the servo loop; returns q_t."""
        self.halt()
        self.commander.reset()
        self._error = None
        self.driver.zero_wrench()
        r = self.driver.read()
        self._p0, self._R0 = np.asarray(r.tcp.p, float), np.asarray(r.tcp.R, float)
        self._target = (self._p0, self._R0)
        self.last_reading = r
        if not self.dry_run:
            self._stop.clear()
            self._thread = threading.Thread(target=self._servo, daemon=True, name="servo")
            self._thread.start()
        return self.state()

    def state(self) -> np.ndarray:
        """Eq. 21's q_t from the latest reading (19-D with a gripper)."""
        if self._p0 is None:
            raise RuntimeError("reset() the arm before reading its state")
        if self._thread is None:  # no servo loop reads it (dry run, or between episodes)
            self.last_reading = self.driver.read()
        r = self.last_reading
        return np.asarray(state_vector(self._p0, self._R0, r.tcp, r.force, r.torque, r.gripper, self.rep.frame))

    def execute(self, actions) -> np.ndarray:
        """Runs H_e actions (``[H_e, action_dim]``, env units), one control period each; returns q_t.
        Nothing moves unless every action passes the safety checks."""
        if self._error is not None:
            raise self._error
        if self._target is None:
            raise RuntimeError("reset() the arm before commanding it")
        ps, Rs, gs = self.commander.targets(np.asarray(actions, float), *self._target)
        for k in range(len(ps)):
            if self.dry_run:
                r = self.driver.read()
                self.log(f"dry run: step {k}: target p={np.round(ps[k], 4).tolist()} gripper={gs[k].tolist()}")
                self.log(f"dry run:   would send {self.driver.command(ps[k], Rs[k], r)}")
                self._target = (ps[k], Rs[k])
                continue
            self.driver.set_gripper(gs[k])
            with self._cond:
                self._target = (ps[k], Rs[k])
                until = self._ticks + self.ticks_per_period
                while self._ticks < until and self._error is None and self._thread.is_alive():
                    self._cond.wait(timeout=1.0)
            if self._error is not None:
                raise self._error
        return self.state()

    def recover(self) -> None:
        """After a stop: the vendor's recovery, then clear the latch (an operator's decision)."""
        self.halt()
        self.driver.recover()
        self.commander.reset()
        self._error = None

    def close(self) -> None:
        self.halt()
        self.driver.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the servo loop ----------------------------------------------------------------------------
    def _servo(self):
        d = self.driver
        try:
            while not self._stop.is_set():
                t = d.begin_tick()
                r = d.read()
                self.last_reading = r
                if self.commander.monitor(r.force, r.torque):
                    raise ForceStop(f"force stop: {self.commander.stopped}; pose held")
                if d.protective_stopped():
                    raise ProtectiveStop("the robot is protective-stopped; recover() once it is safe")
                with self._cond:
                    p, R = self._target
                d.send(d.command(p, R, r))
                d.end_tick(t)
                with self._cond:
                    self._ticks += 1
                    self._cond.notify_all()
        except BaseException as e:  # every exit of the loop leaves the vendor's control mode ...
            try:
                d.hold()
            finally:  # ... before anyone waiting learns why
                with self._cond:
                    self._error = e
                    self._cond.notify_all()

    def halt(self):
        """Stop the servo loop and leave the vendor's control mode; the robot keeps its pose."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
            self.driver.hold()


def run_episode(
    arm: RealArm,
    infer: Callable[[dict], dict],
    observe: Callable[[], dict],
    *,
    max_decisions: int,
    executed_steps: int = 3,
    log: Callable[[str], None] = print,
) -> dict:
    """One policy episode on a real arm: each decision sends ``{"state": q_t, **observe()}`` (the
    cameras' ``images/<name>``) to ``infer`` (a ``stream.serve.ServedPolicy``'s, or an openpi
    client's) and executes the first ``executed_steps`` actions of the returned chunk, each
    projected onto the per-step limits as the simulator projects them. Ends at
    ``max_decisions`` or at a stop (reported, not raised); the arm is left holding its pose."""
    q = arm.reset()
    stop = None
    decisions = 0
    try:
        while decisions < max_decisions:
            chunk = np.array(infer({"state": q.astype(np.float32), **observe()})["actions"], float)
            decisions += 1
            # Each action projected onto the per-step limits and the gripper into [0, 1], as the
            # simulator's safety layer does (robots/mjx_arm.py guarded_target); a non-finite one
            # is still refused before anything moves.
            actions = np.stack([arm.commander.clip_action(u) for u in chunk[:executed_steps]])
            q = arm.execute(actions)
    except (ForceStop, ProtectiveStop) as e:
        stop = str(e)
        log(f"robot: stopped at decision {decisions}: {e}")
    finally:
        arm.halt()
    return {"decisions": decisions, "stop": stop, "final_state": q.tolist()}
