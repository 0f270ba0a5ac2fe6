"""C-MuJoCo slaves for teleoperation without MJX: tests and the plain-scene fallback of experiments/teleop.

``MjSlave`` steps one control period of a robots.scene platform the way
envs.ArmEnv.step does: u_t (Eq. 21, base frame) is clipped to the safety
limits and applied to the TCP pose measured at the start of the period, then
``substeps`` physics steps run the UR force-mode law (Eq. 19) as joint
torques J^T w plus gravity/Coriolis compensation. ``KinematicSlave`` reaches
every target exactly (inverse kinematics on the joint angles, no dynamics),
for checks of the action convention alone.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .. import so3
from ..control import Gains, joint_torque
from ..interface import Representation, SafeCommander, SafetyLimits, apply_delta, state_vector
from ..scene import platform as make_platform
from ..sim import ArmReader
from .kinematics import SlaveKinematics


def _clip(x, lim):
    n = np.linalg.norm(x)
    return x if n <= lim else x * (lim / n)


class MjSlave:
    """One arm of a platform scene under Cartesian force-mode control at 15 Hz."""

    def __init__(
        self,
        platform: str = "ur5e_pgi",
        objects: str = "",
        *,
        timestep: float = 0.002,
        substeps: int = 33,
        gains: Gains = Gains(),
        limits: SafetyLimits = SafetyLimits(),
    ):
        self.scene = make_platform(platform, objects=objects, timestep=timestep)
        self.m = mujoco.MjModel.from_xml_string(self.scene.xml)
        self.d = mujoco.MjData(self.m)
        self.arm = ArmReader(self.m, self.scene.arms[0])
        self.substeps, self.gains, self.limits = substeps, gains, limits
        self.control_dt = substeps * timestep
        self.g = np.zeros(len(self.arm.gripper(self.d)))
        self.commander = SafeCommander(Representation(n_gripper=len(self.g)), limits)
        self.reset()

    @property
    def action_size(self) -> int:
        return 6 + len(self.g)

    def reset(self, q=None) -> None:
        mujoco.mj_resetData(self.m, self.d)
        self.arm.set_home(self.d)
        if q is not None:
            self.d.qpos[self.arm.qadr] = q
        self.g[:] = 0.0
        self.arm.set_ee(self.d, self.g)
        mujoco.mj_forward(self.m, self.d)
        self.p0, self.R0 = self.tcp()
        self.commander.reset()  # a new episode clears a latched force stop

    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.arm.tcp_state(self.d)
        return m.p, m.R

    def q(self) -> np.ndarray:
        return self.arm.q(self.d)[0]

    def state(self) -> np.ndarray:
        f, t = self.arm.wrench(self.d)
        return state_vector(self.p0, self.R0, self.arm.tcp_state(self.d), f, t, self.arm.gripper(self.d))

    def privileged(self) -> np.ndarray:
        """TCP position in the world frame (what envs' privileged vector starts with)."""
        return self.d.site_xpos[self.arm.tcp].copy()

    @property
    def stopped(self) -> str | None:
        """Why the force/torque stop latched (the arm holds until reset()), or None."""
        return self.commander.stopped

    def step(self, u) -> None:
        """One control period through the safety layer (SafeCommander): a malformed or non-finite
        command raises before anything moves; a wrist wrench over the limit latches the force
        stop, after which the arm holds its pose; targets are clipped per step and to the box."""
        u = self.commander.check_action(u)
        p, R = self.tcp()
        if self.commander.monitor(*self.arm.wrench(self.d)):
            p_des, R_des = p, R  # protective stop: hold, gripper as it was
        else:
            p_des = np.clip(
                p + _clip(u[:3], self.limits.max_translation), self.limits.workspace_lo, self.limits.workspace_hi
            )
            R_des = so3.exp(_clip(u[3:6], self.limits.max_rotation)) @ R
            self.g = np.clip(u[6:], 0.0, 1.0)
        self.arm.set_ee(self.d, self.g)
        for _ in range(self.substeps):  # the env's controller law and gains (robots/control.py)
            tcp = self.arm.tcp_state(self.d)
            tau = joint_torque("ur_force_mode", self.gains, tcp, self.arm.bias(self.d), p_des, R_des)
            self.arm.set_torque(self.d, tau)
            mujoco.mj_step(self.m, self.d)
        mujoco.mj_forward(self.m, self.d)  # so tcp()/state() read this step's end, not the last substep's start


class KinematicSlave:
    """A slave that reaches every target exactly: pose = apply_delta(measured, u), joints by IK."""

    def __init__(self, kin: SlaveKinematics | None = None, q0=None, frame: str = "base"):
        self.kin = kin or SlaveKinematics()
        self.frame = frame
        self.qj = np.asarray(self.kin.spec.home if q0 is None else q0, float)
        self.p0, self.R0 = self.tcp()

    def q(self) -> np.ndarray:
        return self.qj.copy()

    def tcp(self):
        return self.kin.fk(self.qj)

    def step(self, u) -> None:
        p, R = self.tcp()
        pt, Rt = apply_delta(p, R, np.asarray(u[:6], float), self.frame)
        self.qj = self.kin.ik(pt, Rt, self.qj)
