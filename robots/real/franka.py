"""FR3 through pylibfranka (``pip install -e '.[franka]'``): Eq. 20's torques in its 1 kHz loop.

The servo loop is libfranka's torque control (``start_torque_control``): each tick
``readOnce`` returns the robot state (and paces the loop at 1 kHz), the driver computes Eq. 20
with ``robots.control.joint_torque("franka_impedance", ...)``, the function the simulator
applies, from that state (``O_T_EE``, ``zero_jacobian``, ``dq``; the Coriolis term from the
model; the robot compensates gravity itself) and ``writeOnce`` sends it. The external wrench is
``O_F_ext_hat_K`` (base axes), tared at reset. A control exception (a reflex, a violated
limit) is recovered with ``automatic_error_recovery`` and raised as ``ProtectiveStop``; ``hold``
finishes the torque motion (the robot keeps its pose). In ``dry_run`` no control starts: the
state comes from ``read_once``.
"""

from __future__ import annotations

import importlib

import numpy as np

from robots.control import Gains, joint_torque
from robots.interface import TcpState, UnsafeCommand
from robots.real.arm import ArmReading, ProtectiveStop

__all__ = ["FrankaDriver"]

STOPPED_MODES = ("kReflex", "kUserStopped", "kOther")


def _pylibfranka():
    try:
        return importlib.import_module("pylibfranka")
    except ImportError as e:
        raise ImportError("the FR3 driver needs pylibfranka: pip install -e '.[franka]'") from e


class FrankaDriver:
    rate_hz = 1000.0

    def __init__(
        self,
        host: str,
        gains: Gains = Gains(),
        *,
        q_home=None,
        dry_run: bool = True,
        realtime: bool = True,
        gripper=None,
    ):
        self.fr = _pylibfranka()
        cfg = self.fr.RealtimeConfig.kEnforce if realtime else self.fr.RealtimeConfig.kIgnore
        self.robot = self.fr.Robot(host, cfg)
        self.model = self.robot.load_model()
        self.gains, self.dry_run = gains, bool(dry_run)
        self.q_home = None if q_home is None else np.asarray(q_home, float)
        self._home_given = q_home is not None
        self._gripper_fn, self._g = gripper, np.zeros(1)
        self._ctrl = None
        self._state = None
        self._tare = np.zeros(6)

    def _robot_state(self):
        if self._ctrl is not None:
            state, _ = self._ctrl.readOnce()
        else:
            state = self.robot.read_once()
        self._state = state
        return state

    def read(self) -> ArmReading:
        s = self._robot_state()
        T = np.asarray(s.O_T_EE, float).reshape(4, 4, order="F")
        J = np.asarray(self.model.zero_jacobian(s), float).reshape(6, 7, order="F")
        q, dq = np.asarray(s.q, float), np.asarray(s.dq, float)
        twist = J @ dq
        wrench = np.asarray(s.O_F_ext_hat_K, float) - self._tare
        tcp = TcpState(p=T[:3, 3], R=T[:3, :3], v=twist[:3], omega=twist[3:], J=J)
        if self.q_home is None:
            self.q_home = q.copy()
        return ArmReading(tcp=tcp, force=wrench[:3], torque=wrench[3:], q=q, dq=dq, gripper=self._g.copy())

    def command(self, p_des, R_des, r: ArmReading) -> np.ndarray:
        coriolis = np.asarray(self.model.coriolis(self._state), float)
        return np.asarray(
            joint_torque("franka_impedance", self.gains, r.tcp, coriolis, p_des, R_des, r.q, r.dq, self.q_home), float
        )

    def send(self, tau) -> None:
        if self.dry_run:
            raise UnsafeCommand("the FR3 driver was opened for a dry run: it sends nothing")
        if self._ctrl is None:
            raise ProtectiveStop("the FR3 torque loop is not running (stopped?)")
        try:
            self._ctrl.writeOnce(self.fr.Torques(np.asarray(tau, float).tolist()))
        except RuntimeError as e:  # pylibfranka's ControlException and kin derive from RuntimeError
            self._ctrl = None
            self.robot.automatic_error_recovery()
            raise ProtectiveStop(f"FR3 control exception (recovered, motion stopped): {e}") from e

    def begin_tick(self):
        if self._ctrl is None and not self.dry_run:
            self._ctrl = self.robot.start_torque_control()
        return None

    def end_tick(self, t) -> None:
        pass  # readOnce paces the loop at 1 kHz

    def set_gripper(self, g) -> None:
        self._g = np.asarray(g, float).reshape(-1)
        if self._gripper_fn is not None:
            self._gripper_fn(self._g)

    def protective_stopped(self) -> bool:
        mode = str(getattr(self._state, "robot_mode", ""))
        return any(mode.endswith(m) for m in STOPPED_MODES)

    def zero_wrench(self) -> None:
        """At each episode's reset: tare the wrench estimate; without a given q_home, the posture
        term holds the joints where this episode begins."""
        s = self._robot_state()
        self._tare = np.asarray(s.O_F_ext_hat_K, float)
        if not self._home_given:
            self.q_home = np.asarray(s.q, float).copy()

    def hold(self) -> None:
        if self._ctrl is not None:
            done = self.fr.Torques([0.0] * 7)
            done.motion_finished = True
            try:
                self._ctrl.writeOnce(done)
            finally:
                self._ctrl = None

    def recover(self) -> None:
        self.hold()
        self.robot.automatic_error_recovery()

    def close(self) -> None:
        try:
            self.hold()
        finally:
            self.robot.stop()
