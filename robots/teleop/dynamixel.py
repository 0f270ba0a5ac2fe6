"""The master arm's servos (Section III-D, graded actuation) and a Dynamixel driver.

Graded by load: high-torque XM540 at J1-J2 carry the gravity loads, an
XC430-T240BB at J3 balances torque and mass, light XC330-T288 at J4-J6 keep
wrist inertia low. All are X-series servos on Protocol 2.0 with 4096 ticks
per revolution and share the control-table addresses used below.

The driver needs ``dynamixel-sdk`` (pip install dynamixel-sdk), imported only
when a port is opened, so nothing else in the package depends on it. Two
modes: ``follow`` (torque on, goal positions streamed: the master tracks the
slave during policy execution) and ``free`` (torque off: the operator moves
the master by hand). Position limits are written to every servo's EEPROM
limits and also enforced here before each goal is sent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TICKS_PER_REV = 4096
PROTOCOL = 2.0
# X-series control table (Protocol 2.0), identical for XM540, XC430 and XC330.
ADDR_OPERATING_MODE = 11
ADDR_MAX_POSITION_LIMIT = 48
ADDR_MIN_POSITION_LIMIT = 52
ADDR_TORQUE_ENABLE = 64
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132
POSITION_CONTROL_MODE = 3


@dataclass(frozen=True)
class Servo:
    """One joint's servo: bus id, resolution, calibration and limits (ticks)."""

    joint: str
    model: str
    id: int
    zero_tick: int = 2048  # tick at which the joint reads 0 rad (calibration)
    sign: int = 1  # +1 if the servo turns with the joint axis, -1 if mirrored
    min_tick: int = 0
    max_tick: int = TICKS_PER_REV - 1
    ticks_per_rev: int = TICKS_PER_REV

    def __post_init__(self):
        if not 0 <= self.id <= 252:
            raise ValueError(f"{self.joint}: Dynamixel id must be in 0..252, got {self.id}")
        if self.sign not in (1, -1):
            raise ValueError(f"{self.joint}: sign must be +1 or -1, got {self.sign}")
        if not self.min_tick <= self.zero_tick <= self.max_tick:
            raise ValueError(
                f"{self.joint}: need min_tick <= zero_tick <= max_tick, got "
                f"{self.min_tick}, {self.zero_tick}, {self.max_tick}"
            )

    @property
    def rad_per_tick(self) -> float:
        return 2 * np.pi / self.ticks_per_rev

    def to_rad(self, tick) -> np.ndarray:
        return self.sign * (np.asarray(tick, float) - self.zero_tick) * self.rad_per_tick

    def to_tick(self, q) -> int:
        return int(round(self.zero_tick + self.sign * float(q) / self.rad_per_tick))

    @property
    def limits_rad(self) -> tuple[float, float]:
        a, b = self.to_rad(self.min_tick), self.to_rad(self.max_tick)
        return float(min(a, b)), float(max(a, b))


_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
_MODELS = ("XM540", "XM540", "XC430-T240BB", "XC330-T288", "XC330-T288", "XC330-T288")
# The elbow stops short of +-180 deg like the UR5e's (self-collision); the others use the full turn.
_ELBOW = (2048 - 1820, 2048 + 1820)


def graded_servos(ids: Sequence[int] = (1, 2, 3, 4, 5, 6)) -> tuple[Servo, ...]:
    """The paper's servo grading, J1..J6, with default calibration (zero at mid-range)."""
    if len(ids) != 6:
        raise ValueError(f"need 6 servo ids, got {list(ids)}")
    return tuple(
        Servo(j, m, i, **({"min_tick": _ELBOW[0], "max_tick": _ELBOW[1]} if k == 2 else {}))
        for k, (j, m, i) in enumerate(zip(_JOINTS, _MODELS, ids))
    )


def check_reading(q, servos: Sequence[Servo]) -> np.ndarray:
    """A joint reading in rad, checked: right length, finite, inside the servo limits (with a tick of slack)."""
    q = np.asarray(q, float)
    if q.shape != (len(servos),):
        raise ValueError(f"master reading must have shape ({len(servos)},), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"master reading is not finite: {q.tolist()}")
    for s, qi in zip(servos, q):
        lo, hi = s.limits_rad
        if not lo - s.rad_per_tick <= qi <= hi + s.rad_per_tick:
            raise ValueError(f"master joint {s.joint} reads {qi:.4f} rad, outside its range {lo:.4f}..{hi:.4f}")
    return q


class DynamixelMaster:
    """The hardware master on a U2D2-style serial port. Same interface as sim_master.SimMaster.

    ``profile_velocity`` (units of 0.229 rev/min; 50 is about 1.2 rad/s) caps
    how fast the servos move to a goal, so aligning a master that starts far
    from the slave is a slow move rather than a jump (0 would mean no cap).
    """

    def __init__(
        self,
        port: str = "/dev/ttyUSB0",
        baudrate: int = 1_000_000,
        servos: Sequence[Servo] | None = None,
        profile_velocity: int = 50,
    ):
        self.servos = tuple(servos or graded_servos())
        self.port_name, self.baudrate, self.profile_velocity = port, baudrate, profile_velocity
        self.mode = None
        self._open()

    def _open(self):
        try:
            import dynamixel_sdk as sdk
        except ImportError as e:
            raise ImportError("the hardware master needs dynamixel-sdk: pip install dynamixel-sdk") from e
        self.sdk = sdk
        self.port = sdk.PortHandler(self.port_name)
        self.packet = sdk.PacketHandler(PROTOCOL)
        if not self.port.openPort():
            raise OSError(f"cannot open {self.port_name}")
        if not self.port.setBaudRate(self.baudrate):
            raise OSError(f"cannot set {self.baudrate} baud on {self.port_name}")
        self.reader = sdk.GroupSyncRead(self.port, self.packet, ADDR_PRESENT_POSITION, 4)
        self.writer = sdk.GroupSyncWrite(self.port, self.packet, ADDR_GOAL_POSITION, 4)
        for s in self.servos:
            if not self.reader.addParam(s.id):
                raise OSError(f"cannot add servo {s.id} ({s.joint}) to the sync read")
            self._write(s, ADDR_TORQUE_ENABLE, 0, 1)  # EEPROM below is writable only with torque off
            self._write(s, ADDR_OPERATING_MODE, POSITION_CONTROL_MODE, 1)
            self._write(s, ADDR_MIN_POSITION_LIMIT, s.min_tick, 4)
            self._write(s, ADDR_MAX_POSITION_LIMIT, s.max_tick, 4)
            self._write(s, ADDR_PROFILE_VELOCITY, self.profile_velocity, 4)
        self.mode = "free"

    def _write(self, s: Servo, addr: int, value: int, size: int):
        fn = {1: self.packet.write1ByteTxRx, 4: self.packet.write4ByteTxRx}[size]
        res, err = fn(self.port, s.id, addr, int(value))
        if res != self.sdk.COMM_SUCCESS or err != 0:
            why = self.packet.getTxRxResult(res) if res != self.sdk.COMM_SUCCESS else self.packet.getRxPacketError(err)
            raise OSError(f"servo {s.id} ({s.joint}): write {value} at {addr} failed: {why}")

    def read(self) -> np.ndarray:
        """Joint angles in rad (slave convention), checked."""
        res = self.reader.txRxPacket()
        if res != self.sdk.COMM_SUCCESS:
            raise OSError(f"sync read failed: {self.packet.getTxRxResult(res)}")
        ticks = []
        for s in self.servos:
            if not self.reader.isAvailable(s.id, ADDR_PRESENT_POSITION, 4):
                raise OSError(f"no position from servo {s.id} ({s.joint})")
            t = self.reader.getData(s.id, ADDR_PRESENT_POSITION, 4)
            ticks.append(t - (1 << 32) if t >= 1 << 31 else t)  # the register is a signed 32-bit value
        return check_reading([s.to_rad(t) for s, t in zip(self.servos, ticks)], self.servos)

    def read_gripper(self):
        return None  # no trigger servo in the paper's master

    def set_mode(self, mode: str) -> None:
        if mode not in ("follow", "free"):
            raise ValueError(f"mode must be 'follow' or 'free', got {mode!r}")
        if mode == self.mode:
            return
        if mode == "follow":
            # goal = where it stands, before torque comes on, so enabling never jumps
            self.command(self.read(), _check_mode=False)
        for s in self.servos:
            self._write(s, ADDR_TORQUE_ENABLE, 1 if mode == "follow" else 0, 1)
        self.mode = mode

    def command(self, q, _check_mode: bool = True) -> None:
        """Goal positions (rad, slave convention) for follow mode, clipped to each servo's limits."""
        if _check_mode and self.mode != "follow":
            raise RuntimeError("position commands need follow mode (the operator holds the master in free mode)")
        q = np.asarray(q, float)
        if q.shape != (len(self.servos),) or not np.all(np.isfinite(q)):
            raise ValueError(f"master command must be {len(self.servos)} finite angles, got {q.tolist()}")
        self.writer.clearParam()
        for s, qi in zip(self.servos, q):
            t = int(np.clip(s.to_tick(qi), s.min_tick, s.max_tick)) & 0xFFFFFFFF
            if not self.writer.addParam(s.id, list(t.to_bytes(4, "little"))):
                raise OSError(f"cannot queue goal for servo {s.id}")
        res = self.writer.txPacket()
        if res != self.sdk.COMM_SUCCESS:
            raise OSError(f"sync write failed: {self.packet.getTxRxResult(res)}")

    def advance(self, dt: float) -> None:
        """Time passes by itself on hardware (the caller's loop keeps the rate)."""

    def close(self) -> None:
        try:
            self.set_mode("free")
        finally:
            self.port.closePort()
