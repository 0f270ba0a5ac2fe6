"""UR5e through ur-rtde (``pip install -e '.[ur]'``): Eq. 19's wrench in UR force mode.

Each servo tick (500 Hz on an e-Series) reads the TCP pose, speed and wrench over RTDE
(``getActualTCPPose``: position and rotation vector in the base frame; ``getActualTCPForce``:
the wrench at the TCP in base axes), computes Eq. 19's wrench with ``robots.control``'s
``ur_force_mode_wrench`` (the function the simulator applies as J^T w) and sends it with
``forceMode(base frame, all six axes compliant, wrench, type 2, speed limits)``. ``hold``
is ``forceModeStop`` (back to position control, the robot keeps its pose); ``close`` also stops
the control script. Commands refused by a protective-stopped robot raise ``ProtectiveStop``;
``recover`` unlocks the stop through the dashboard server and re-uploads the control script.
The gripper is a tool digital output (closed at g >= 0.5) unless a ``gripper`` callable is given.
In ``dry_run`` only the receive interface connects: nothing takes control of the robot.
"""

from __future__ import annotations

import importlib

import numpy as np

from robots import so3
from robots.control import Gains, ur_force_mode_wrench
from robots.interface import TcpState, UnsafeCommand
from robots.real.arm import ArmReading, ProtectiveStop

__all__ = ["URDriver", "ForceModeCommand"]


def _vendor(name: str):
    try:
        return importlib.import_module(name)
    except ImportError as e:
        raise ImportError(f"the UR driver needs ur-rtde ({name}): pip install -e '.[ur]'") from e


class ForceModeCommand(tuple):
    """``forceMode``'s arguments: (task_frame, selection_vector, wrench, type, limits)."""

    def __repr__(self):
        return f"forceMode(wrench={np.round(self[2], 3).tolist()}, limits={self[4]})"


class URDriver:
    rate_hz = 500.0

    def __init__(
        self,
        host: str,
        gains: Gains = Gains(),
        *,
        dry_run: bool = True,
        f_c: float = 1.0,
        max_rot_speed: float = 1.0,
        gripper=None,
    ):
        self.host, self.gains, self.dry_run, self.f_c = host, gains, bool(dry_run), float(f_c)
        self.limits = [float(gains.sat_v)] * 3 + [float(max_rot_speed)] * 3  # compliant axes: max speeds
        rtde_receive = _vendor("rtde_receive")
        self.recv = rtde_receive.RTDEReceiveInterface(host)
        self.ctrl = self.io = None
        if not self.dry_run:
            self.ctrl = _vendor("rtde_control").RTDEControlInterface(host)
            if gripper is None:
                self.io = _vendor("rtde_io").RTDEIOInterface(host)
        self._gripper_fn, self._g = gripper, np.zeros(1)
        self._tare = np.zeros(6)
        self._in_force_mode = False

    def read(self) -> ArmReading:
        pose = np.asarray(self.recv.getActualTCPPose(), float)
        speed = np.asarray(self.recv.getActualTCPSpeed(), float)
        wrench = np.asarray(self.recv.getActualTCPForce(), float) - self._tare
        tcp = TcpState(p=pose[:3], R=so3.exp(pose[3:]), v=speed[:3], omega=speed[3:])
        q, dq = np.asarray(self.recv.getActualQ(), float), np.asarray(self.recv.getActualQd(), float)
        return ArmReading(tcp=tcp, force=wrench[:3], torque=wrench[3:], q=q, dq=dq, gripper=self._g.copy())

    def command(self, p_des, R_des, r: ArmReading) -> ForceModeCommand:
        g = self.gains
        w = ur_force_mode_wrench(
            p_des, R_des, r.tcp.p, r.tcp.R, r.tcp.v, r.tcp.omega,
            kp=g.kp, kv=g.kv, kr=g.kr, kw=g.kw, sat_p=g.sat_p, sat_v=g.sat_v, f_c=self.f_c,
        )  # fmt: skip
        return ForceModeCommand(([0.0] * 6, [1] * 6, np.asarray(w, float).tolist(), 2, self.limits))

    def send(self, command: ForceModeCommand) -> None:
        if self.ctrl is None:
            raise UnsafeCommand("the UR driver was opened for a dry run: it sends nothing")
        self._in_force_mode = True
        if not self.ctrl.forceMode(*command):
            if self.recv.isProtectiveStopped():
                raise ProtectiveStop("UR protective stop: forceMode refused")
            raise ProtectiveStop("UR refused forceMode (is the robot in remote control, its script running?)")

    def begin_tick(self):
        return None if self.ctrl is None else self.ctrl.initPeriod()

    def end_tick(self, t) -> None:
        if self.ctrl is not None:
            self.ctrl.waitPeriod(t)

    def set_gripper(self, g) -> None:
        self._g = np.asarray(g, float).reshape(-1)
        if self._gripper_fn is not None:
            self._gripper_fn(self._g)
        elif self.io is not None:
            self.io.setToolDigitalOut(0, bool(self._g[0] >= 0.5))

    def protective_stopped(self) -> bool:
        return bool(self.recv.isProtectiveStopped())

    def zero_wrench(self) -> None:
        if self.ctrl is not None:
            self.ctrl.zeroFtSensor()
            self._tare = np.zeros(6)
        else:  # read-only: tare in software
            self._tare = np.asarray(self.recv.getActualTCPForce(), float)

    def hold(self) -> None:
        if self.ctrl is not None and self._in_force_mode:
            self.ctrl.forceModeStop()
            self._in_force_mode = False

    def recover(self) -> None:
        dash = _vendor("dashboard_client").DashboardClient(self.host)
        dash.connect()
        try:
            dash.closeSafetyPopup()
            dash.unlockProtectiveStop()  # refused within 5 s of the stop (UR's rule)
        finally:
            dash.disconnect()
        if self.ctrl is not None:
            self.ctrl.reuploadScript()

    def close(self) -> None:
        try:
            self.hold()
        finally:
            if self.ctrl is not None:
                self.ctrl.stopScript()
                self.ctrl.disconnect()
            self.recv.disconnect()
