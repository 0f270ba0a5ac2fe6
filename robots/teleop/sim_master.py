"""A simulated master arm: a MuJoCo model of the scaled UR5e-isomorphic master, servos and a hand.

Same interface as dynamixel.DynamixelMaster (read / read_gripper / set_mode /
command / advance), so MasterTeleop cannot tell them apart.

- follow mode: each joint's servo is a position loop on the commanded slave
  angle, as the Dynamixel's position control is, with the goal's rate fed
  forward (the servos' velocity feedforward gain) so a moving slave is not
  trailed by a lag that would show up as a jump at take-over.
- free mode: servo torque is off and the operator's hand drives the joints
  (a stiffer, damped position loop on the operator's intended angles: a hand
  holding the master). The intent comes from an ``OperatorScript`` (joint
  trajectory) plus ``Tremor``.

Loop gains come from a bandwidth (servo 5 Hz, hand 6 Hz, critically damped)
and the joint inertias, so masters of every scale factor behave alike.
Readings are quantised to the encoders' 4096 ticks per revolution. Gravity
is switched off in the model: on the hardware J1-J2 carry it with their
integral term in follow mode and the hand carries it in free mode, so it
only adds a sag that neither mode shows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from .. import get
from .._xml import Fragment, mjcf_document, num, vec
from .dynamixel import Servo, check_reading, graded_servos
from .kinematics import check_scale, scaled_spec, tcp_offset


@dataclass(frozen=True)
class Tremor:
    """Hand tremor: per joint, a sum of sinusoids near ``frequency_hz`` with random phases.

    ``amplitude_rad`` is each joint's peak deviation (physiological tremor is
    8-12 Hz and, at a master's joints, a few milliradians).
    """

    amplitude_rad: float = 0.0
    frequency_hz: float = 9.0
    components: int = 3
    seed: int = 0

    def __post_init__(self):
        if not (np.isfinite(self.amplitude_rad) and self.amplitude_rad >= 0):
            raise ValueError(f"tremor amplitude must be >= 0 and finite, got {self.amplitude_rad}")
        if not (np.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            raise ValueError(f"tremor frequency must be > 0, got {self.frequency_hz}")

    def sampler(self, dof: int = 6) -> Callable[[float], np.ndarray]:
        rng = np.random.default_rng(self.seed)
        f = self.frequency_hz * rng.uniform(0.85, 1.15, (dof, self.components))
        ph = rng.uniform(0, 2 * np.pi, (dof, self.components))
        a = self.amplitude_rad / self.components  # peak of the sum is at most amplitude_rad
        return lambda t: a * np.sin(2 * np.pi * f * t + ph).sum(-1)


def min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


class OperatorScript:
    """Joint-space intent: min-jerk moves through waypoints given as offsets from the grab configuration.

    ``waypoints``: [(duration_s, dq (6,), gripper or None)]; each move lasts
    its duration and ends at start + dq. Time is counted from ``grab``.
    """

    def __init__(self, waypoints: Sequence[tuple[float, Sequence[float], float | None]], tremor: Tremor = Tremor()):
        self.waypoints = []
        for k, (dur, dq, g) in enumerate(waypoints):
            dq = np.asarray(dq, float)
            if not (np.isfinite(dur) and dur > 0) or dq.shape != (6,) or not np.all(np.isfinite(dq)):
                raise ValueError(f"waypoint {k}: need a positive duration and 6 finite offsets, got {dur}, {dq}")
            if g is not None and not 0.0 <= g <= 1.0:
                raise ValueError(f"waypoint {k}: gripper must be in [0, 1], got {g}")
            self.waypoints.append((float(dur), dq, g))
        self.tremor = tremor
        self._tremor = tremor.sampler()
        self.q0, self.g0 = None, 0.0

    def grab(self, q0, gripper: float = 0.0) -> None:
        self.q0, self.g0 = np.asarray(q0, float).copy(), float(gripper)

    @property
    def duration(self) -> float:
        return sum(w[0] for w in self.waypoints)

    def intent(self, t: float) -> tuple[np.ndarray, float]:
        """(joint angles the hand aims at, gripper) at time t after the grab, tremor included."""
        if self.q0 is None:
            raise RuntimeError("OperatorScript.grab(q) must be called when the operator takes the master")
        prev, g, t0 = np.zeros(6), self.g0, 0.0
        q = prev
        for dur, dq, gk in self.waypoints:
            if t < t0 + dur:
                q = prev + (dq - prev) * min_jerk((t - t0) / dur)
                break
            prev, q, t0 = dq, dq, t0 + dur
            g = g if gk is None else gk
        return self.q0 + q + self._tremor(t), g


def master_mjcf(
    scale: float,
    arm: str = "ur5e",
    ee: str | None = "pgi_140_80",
    *,
    timestep: float = 0.001,
    servo_kp: float = 1.0,
    servo_kv: float = 0.1,
    armature: float = 0.01,
    joint_damping: float = 0.005,
    density_ratio: float = 0.1,
) -> str:
    """MJCF of the master: the scaled slave chain, a ``tcp`` site at the scaled slave TCP, position servos.

    Servo gains (N m/rad, N m s/rad; SimMaster sets its own) and the armature, which stands for the
    gearboxes' reflected inertia. ``density_ratio`` 0.1: printed links and
    servos weigh about a tenth of a geometrically similar UR5e (about 0.26 kg
    at half size).
    """
    s = check_scale(scale)
    spec = scaled_spec(get(arm), s, density_ratio=density_ratio)
    # a printed joint on bearings has little of the slave's gearbox damping; the servo loop supplies it
    spec = dataclasses.replace(
        spec, links=tuple(dataclasses.replace(l, armature=armature, damping=joint_damping) for l in spec.links)
    )
    frag = spec.mjcf_fragment()
    tcp = tcp_offset(ee)
    tcp[:3, 3] *= s  # the master's TCP is the scaled slave TCP
    T = spec.flange.matrix() @ tcp
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, T[:3, :3].ravel())
    tag = f'<site name="{spec.flange_site}"'
    site = f'<site name="tcp" pos="{vec(T[:3, 3])}" quat="{vec(quat)}" size="{num(0.004 * s)}"/>'
    body = frag.body.replace(tag, site + tag, 1)
    acts = [
        f'<general name="{j}_servo" joint="{j}" gainprm="{num(servo_kp)}" biastype="affine" '
        f'biasprm="0 {num(-servo_kp)} {num(-servo_kv)}"/>'
        for j in spec.joint_names
    ]
    return mjcf_document("master", "", Fragment(body, actuator=acts), timestep=timestep)


class SimMaster:
    """The simulated master of link scale factor ``scale``; ``operator`` supplies the intent in free mode."""

    def __init__(
        self,
        scale: float = 0.5,
        *,
        operator: OperatorScript | None = None,
        servos: Sequence[Servo] | None = None,
        ee: str | None = "pgi_140_80",
        servo_hz: float = 5.0,
        hand_hz: float = 6.0,
        damping_ratio: float = 1.0,
        timestep: float = 0.001,
        q0=None,
        quantize: bool = True,
        feedforward: bool = True,
    ):
        self.scale = check_scale(scale)
        self.feedforward = feedforward
        self.servos = tuple(servos or graded_servos())
        self.operator = operator
        self.m = mujoco.MjModel.from_xml_string(master_mjcf(self.scale, ee=ee, timestep=timestep))
        self.m.opt.gravity[:] = 0.0
        self.d = mujoco.MjData(self.m)
        self.site = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self.quantize = quantize
        q0 = get("ur5e").home if q0 is None else q0
        self.d.qpos[:6] = q0
        self.d.ctrl[:6] = q0
        mujoco.mj_forward(self.m, self.d)
        # Loop gains from a bandwidth and the joint inertias at the start pose, so a master of any
        # scale tracks alike (a bigger arm has stiffer servos and is held by a firmer hand).
        M = np.zeros((self.m.nv, self.m.nv))
        mujoco.mj_fullM(self.m, self.d, M)
        inertia = np.diag(M)[:6]
        self.gains = {}
        for mode, hz in (("follow", servo_hz), ("free", hand_hz)):
            if not (np.isfinite(hz) and hz > 0):
                raise ValueError(f"{mode} bandwidth must be positive, got {hz}")
            kp = inertia * (2 * np.pi * hz) ** 2
            kv = np.maximum(2 * damping_ratio * np.sqrt(kp * inertia) - self.m.dof_damping[:6], 0.0)
            self.gains[mode] = (kp, kv)
        self.mode = "follow"
        self._set_gains("follow")
        self.t_free = 0.0
        self._goal = np.array(q0, float)
        self._goal_v = np.zeros(6)
        self._goal_t = self.d.time

    def _set_gains(self, mode: str) -> None:
        kp, kv = self.gains[mode]
        self.m.actuator_gainprm[:6, 0] = kp
        self.m.actuator_biasprm[:6, 1] = -kp
        self.m.actuator_biasprm[:6, 2] = -kv

    # -- the device interface ----------------------------------------------------
    def read(self) -> np.ndarray:
        q = self.d.qpos[:6].copy()
        if self.quantize:
            q = np.array([s.to_rad(s.to_tick(qi)) for s, qi in zip(self.servos, q)])
        return check_reading(q, self.servos)

    def read_gripper(self):
        if self.mode != "free" or self.operator is None:
            return None
        return self.operator.intent(self.t_free)[1]

    def set_mode(self, mode: str) -> None:
        if mode not in ("follow", "free"):
            raise ValueError(f"mode must be 'follow' or 'free', got {mode!r}")
        if mode == self.mode:
            return
        if mode == "free":
            if self.operator is None:
                raise RuntimeError("free mode needs an operator to move the simulated master")
            self.operator.grab(self.d.qpos[:6])
            self.t_free = 0.0
        else:
            self._goal = self.d.qpos[:6].copy()  # torque on where it stands: no jump
            self._goal_v[:] = 0.0
            self._goal_t = self.d.time
        self.mode = mode
        self._set_gains(mode)

    def command(self, q) -> None:
        """A position goal (rad). Its rate of change is fed forward, as the Dynamixel's velocity
        feedforward gain does, so the master keeps pace with a moving slave instead of lagging it."""
        if self.mode != "follow":
            raise RuntimeError("position commands need follow mode (the operator holds the master in free mode)")
        q = np.asarray(q, float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"master command must be 6 finite angles, got {q.tolist()}")
        lo, hi = np.array([s.limits_rad for s in self.servos]).T
        q = np.clip(q, lo, hi)
        dt = self.d.time - self._goal_t
        self._goal_v = (q - self._goal) / dt if self.feedforward and dt > 1e-9 else np.zeros(6)
        self._goal, self._goal_t = q, self.d.time

    def advance(self, dt: float) -> None:
        """Run the master's physics for dt seconds (the operator's intent is resampled every physics step)."""
        n = max(1, int(round(dt / self.m.opt.timestep)))
        kp, kv = self.gains["follow"]
        lo, hi = np.array([s.limits_rad for s in self.servos]).T
        for _ in range(n):
            if self.mode == "free":
                self.d.ctrl[:6] = self.operator.intent(self.t_free)[0]
                self.t_free += self.m.opt.timestep
            else:
                # goal extrapolated along its last rate; ctrl offset so the damping acts on the velocity error
                goal = np.clip(self._goal + self._goal_v * (self.d.time - self._goal_t), lo, hi)
                self.d.ctrl[:6] = goal + kv / kp * self._goal_v
            mujoco.mj_step(self.m, self.d)

    # -- for tests and display -----------------------------------------------------------
    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """The master's own TCP site in its base frame (s times the slave's TCP position at equal angles)."""
        mujoco.mj_kinematics(self.m, self.d)
        return self.d.site_xpos[self.site].copy(), self.d.site_xmat[self.site].reshape(3, 3).copy()
