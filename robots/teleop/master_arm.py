"""Isomorphic master-arm teleoperation (Fig. 6): joint correspondence in, Eq. 21 TCP increments out.

The master has the UR5e's joints and axes, so its angles are the slave's
angles (up to the servos' calibration, see dynamixel.Servo): no inverse
kinematics anywhere. Two modes keep device and action distribution the same
for demonstrations and online corrections:

- policy execution (not engaged): the master follows the slave; its servos
  get the slave's joint angles as position goals every control step, so the
  two stay aligned and a take-over starts where the slave is;
- intervention (engaged): servo torque is off, the operator moves the
  master, and its angles are the slave's joint target.

Before storage the joint target becomes a TCP increment, exactly as the
keyboard emits it: the slave's forward kinematics at the master's angles
gives the target TCP pose, and u_t is its delta from the TCP pose measured
at the start of the step (robots.interface.pose_delta, the frame of the
Representation), clipped to the per-step safety limits. The slave then
reaches the master's pose instead of integrating increments, so tracking
errors do not accumulate over a long correction.
"""

from __future__ import annotations

import numpy as np

from ..interface import Representation, SafeCommander, SafetyLimits, pose_delta
from .kinematics import SlaveKinematics


class MisalignedMaster(RuntimeError):
    """The master is too far from the slave to take over without a jump."""


class MasterTeleop:
    """Mode logic and the joint -> TCP-increment conversion for any master device.

    ``device`` is a sim_master.SimMaster or dynamixel.DynamixelMaster (read,
    read_gripper, set_mode, command, advance). ``joint_offset`` is added to
    the master's angles (a fixed calibration beyond the servos' own).
    """

    def __init__(
        self,
        device,
        kin: SlaveKinematics | None = None,
        rep: Representation = Representation(),
        limits: SafetyLimits = SafetyLimits(),
        *,
        joint_offset=None,
        align_tol_rad: float = 0.05,
        align_tol_m: float = 0.005,
    ):
        if rep.n_gripper != 1:
            raise ValueError("the master arm drives a one-command gripper (Representation(n_gripper=1))")
        for name, v in (("align_tol_rad", align_tol_rad), ("align_tol_m", align_tol_m)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        self.device, self.kin = device, kin or SlaveKinematics()
        self.rep, self.commander = rep, SafeCommander(rep, limits)
        self.offset = np.zeros(self.kin.dof) if joint_offset is None else np.asarray(joint_offset, float)
        if self.offset.shape != (self.kin.dof,) or not np.all(np.isfinite(self.offset)):
            raise ValueError(f"joint_offset must be {self.kin.dof} finite angles")
        self.align_tol, self.align_tol_m = align_tol_rad, align_tol_m
        self.engaged = False
        self.gripper = np.zeros(1)
        self.clipped = 0  # steps whose increment hit the per-step limits
        self.target = None  # last slave TCP target (p, R), base frame
        device.set_mode("follow")

    def slave_angles(self, q_master=None) -> np.ndarray:
        """The joint-correspondence command: master angles (read now if not given) as slave angles."""
        q = self.device.read() if q_master is None else np.asarray(q_master, float)
        if q.shape != (self.kin.dof,) or not np.all(np.isfinite(q)):
            raise ValueError(f"master reading must be {self.kin.dof} finite angles, got {np.asarray(q).tolist()}")
        return self.kin.check_q(q + self.offset, "slave angles from the master")

    def follow(self, q_slave) -> None:
        """Policy execution: stream the slave's angles to the master's servos."""
        if self.engaged:
            raise RuntimeError("the master does not follow the slave while the operator holds it")
        q = self.kin.check_q(q_slave, "slave joint angles")
        self.device.command(q - self.offset)

    def take_over(self, q_slave, gripper=0.0) -> None:
        """Intervention starts: servos go limp; refused if the master has not caught up with the slave."""
        if self.engaged:
            return
        q_m, q_s = self.slave_angles(), self.kin.check_q(q_slave, "slave joint angles")
        err = np.abs(q_m - q_s)
        if err.max() > self.align_tol:
            j = int(err.argmax())
            raise MisalignedMaster(
                f"master is {err[j]:.3f} rad off the slave at joint {j} "
                f"(tolerance {self.align_tol} rad); let it follow longer before taking over"
            )
        # the first command would move the TCP by this much: bound it in Cartesian terms too
        dp = np.linalg.norm(self.kin.fk(q_m)[0] - self.kin.fk(q_s)[0])
        if dp > self.align_tol_m:
            raise MisalignedMaster(
                f"master TCP is {dp * 1e3:.1f} mm off the slave's (tolerance "
                f"{self.align_tol_m * 1e3:.1f} mm); let it follow longer before taking over"
            )
        g = np.atleast_1d(np.asarray(gripper, float))
        if g.shape != (1,) or not np.isfinite(g[0]):
            raise ValueError(f"gripper must be one finite value, got {gripper!r}")
        self.gripper = np.clip(g, 0.0, 1.0)
        self.device.set_mode("free")
        self.engaged = True

    def hand_back(self) -> None:
        """Back to the policy: servos hold where the master stands, then follow the slave again."""
        if not self.engaged:
            return
        self.device.set_mode("follow")
        self.engaged = False

    def action(self, p_tcp, R_tcp) -> np.ndarray:
        """u_t from the master's angles now and the slave's measured TCP pose (base frame)."""
        if not self.engaged:
            raise RuntimeError("action() is the operator's command; take_over() first")
        p, R = self.kin.fk(self.slave_angles())
        self.target = (p, R)
        z = pose_delta(np.asarray(p_tcp, float), np.asarray(R_tcp, float), p, R, self.rep.frame)
        g = self.device.read_gripper()
        if g is not None:
            if not np.isfinite(g):
                raise ValueError(f"gripper reading is not finite: {g}")
            self.gripper = np.clip(np.atleast_1d(float(g)), 0.0, 1.0)
        u = np.concatenate([z, self.gripper])
        c = self.commander.clip_action(u)
        self.clipped += int(not np.allclose(c, u))
        return self.commander.check_action(c)
