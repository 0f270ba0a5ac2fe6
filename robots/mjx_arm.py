"""One mounted arm in a compiled MJX scene, in jax: its ids, what it measures, how it is driven.

``ArmSlot`` holds the static ids of an arm that robots.scene mounted (numpy, closed
over under jit), built by ``arm_slot``. The functions read the arm in its base
frame, as a real arm reports it (TCP pose, twist and Jacobian, the tared wrist
wrench, the gripper or hand state), compute the joint torques of its Cartesian
controller (Eq. 19 for UR arms, Eq. 20 for the FR3), turn a step-mode delta into
a clipped Cartesian target (Eq. 22), and solve inverse kinematics. The readings
are robots/sim.py's, which ArmReader uses on C MuJoCo, so both paths agree.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from . import so3
from .control import Gains, joint_torque
from .interface import Representation, SafetyLimits
from .pgi import STROKE
from .sim import Names, TcpState, arm_ids, in_base_frame, mjx_site_state, wrist_wrench


@dataclasses.dataclass(frozen=True)
class ArmSlot:
    """Static ids of one mounted arm in the compiled model (numpy; closed over under jit)."""

    arm: object  # robots.scene.MountedArm
    controller: str  # "ur_force_mode" | "franka_impedance" (robots.control.joint_torque)
    base: int
    tcp: int
    ft: int
    mount: int
    f_adr: int
    t_adr: int
    qadr: np.ndarray
    dadr: np.ndarray
    motors: np.ndarray
    ee_act: np.ndarray
    ee_kind: str  # "pgi" | "l20"
    ee_ctrl_offset: np.ndarray
    ee_ctrl_scale: np.ndarray
    ee_tendon: int  # PGI opening-width tendon
    ee_qadr: np.ndarray  # L20 actuated joints
    ee_range: np.ndarray
    home: np.ndarray
    gains: Gains

    @property
    def n_g(self) -> int:
        return len(self.ee_act)

    @property
    def action_size(self) -> int:  # this arm's part of u_t and q_t (Eq. 21)
        return Representation(n_gripper=self.n_g).action_dim

    @property
    def state_size(self) -> int:
        return Representation(n_gripper=self.n_g).state_dim


def arm_slot(m: mujoco.MjModel, arm, gains: Gains) -> ArmSlot:
    """The ArmSlot of ``arm`` (a MountedArm with an end effector) in the compiled model ``m``."""
    spec, ee, n = arm.spec, arm.end_effector, Names(m)
    zeros, ones = np.zeros(len(ee.cmd_names)), np.ones(len(ee.cmd_names))
    off, one = np.atleast_1d(ee.ctrl(zeros)), np.atleast_1d(ee.ctrl(ones))
    kind = "pgi" if ee.name == "pgi_140_80" else "l20"
    tendon, ee_qadr, ee_range = -1, np.zeros(0, int), np.ones(len(ee.cmd_names))
    if kind == "pgi":
        tendon = n.tendon(arm.prefix + "pgi_width")
    else:
        ee_qadr = np.array([m.jnt_qposadr[n.joint(f"{arm.prefix}l20_{c}")] for c in ee.cmd_names])
        ee_range = np.asarray(ee.ranges, float)
    return ArmSlot(
        arm=arm,
        controller="franka_impedance" if arm.arm == "fr3" else "ur_force_mode",
        **arm_ids(m, arm),
        ee_kind=kind,
        ee_ctrl_offset=off,
        ee_ctrl_scale=one - off,
        ee_tendon=tendon,
        ee_qadr=ee_qadr,
        ee_range=ee_range,
        home=np.asarray(spec.home, float),
        gains=gains,
    )


# -- measurement -----------------------------------------------------------------
def base_frame(d, s: ArmSlot):
    return d.xpos[s.base], d.xmat[s.base]


def tcp_world(d, s: ArmSlot):
    return d.site_xpos[s.tcp], d.site_xmat[s.tcp]


def tcp_state(mx, d, s: ArmSlot) -> TcpState:
    """The TCP's state and its 6 x n arm Jacobian, all in the arm's base frame."""
    return in_base_frame(*base_frame(d, s), mjx_site_state(mx, d, s.tcp), s.dadr)


def wrench(mx, d, s: ArmSlot):
    """External force/torque at the wrist sensor, tared, base frame (robots.sim.wrist_wrench)."""
    return wrist_wrench(mx, d, s.ft, s.f_adr, s.t_adr, s.mount, base_frame(d, s)[1])


def ee_state(d, s: ArmSlot):
    """The measured end-effector state in [0, 1]: PGI closure, or each L20 command's joint position."""
    if s.ee_kind == "pgi":
        return jnp.atleast_1d(1.0 - d.ten_length[s.ee_tendon] / STROKE)
    return d.qpos[s.ee_qadr] / s.ee_range


# -- control ------------------------------------------------------------------------
def ee_ctrl(s: ArmSlot, g):
    """Actuator controls of normalised end-effector commands g (linear in g for both hands)."""
    return s.ee_ctrl_offset + s.ee_ctrl_scale * g


def torque(mx, d, s: ArmSlot, p_des, R_des):
    """The arm's motor torques towards a base-frame target under its controller (Eq. 19 or 20)."""
    return joint_torque(
        s.controller,
        s.gains,
        tcp_state(mx, d, s),
        d.qfrc_bias[s.dadr],
        p_des,
        R_des,
        q=d.qpos[s.qadr],
        dq=d.qvel[s.dadr],
        q_home=s.home,
    )


def clip_norm(x, limit):
    n = jnp.linalg.norm(x)
    return x * jnp.minimum(1.0, limit / jnp.maximum(n, 1e-12))


# Why a guarded step held the arm instead of moving it (``guarded_target``); 0: it moved.
# FAULT_DIVERGED: the simulated physics of a step came out non-finite, so the step was undone
# (the simulator's own protective stop: MuJoCo's C engine resets a diverging simulation).
FAULT_NONE, FAULT_NONFINITE, FAULT_FORCE, FAULT_DIVERGED = 0, 1, 2, 3
FAULTS = {FAULT_NONFINITE: "non-finite command", FAULT_FORCE: "force/torque stop", FAULT_DIVERGED: "physics diverged"}


def guarded_target(p, R, u, force, torque, limits: SafetyLimits = SafetyLimits()):
    """The simulated arm's safety layer, the in-graph twin of ``robots.interface.SafeCommander``:
    every command passes here before the arm moves. Returns (p', R', fault).

    - a command with NaN or inf is refused: the arm holds its pose (fault FAULT_NONFINITE);
    - the measured wrench (the last sensor reading) over ``max_force`` / ``max_torque``, or
      non-finite, stops motion like a protective stop: the arm holds (FAULT_FORCE);
    - otherwise the per-step translation and rotation are clipped to their limits and the
      target to the workspace box (base frame).
    """
    finite = jnp.all(jnp.isfinite(u))
    wrench_ok = jnp.all(jnp.isfinite(force)) & jnp.all(jnp.isfinite(torque))
    over = (
        ~wrench_ok
        | (jnp.linalg.norm(jnp.where(wrench_ok, force, 0.0)) > limits.max_force)
        | (jnp.linalg.norm(jnp.where(wrench_ok, torque, 0.0)) > limits.max_torque)
    )
    p_des, R_des = step_target(p, R, jnp.where(finite, u, 0.0), limits)
    p_des = jnp.clip(p_des, jnp.asarray(limits.workspace_lo), jnp.asarray(limits.workspace_hi))
    fault = jnp.where(~finite, FAULT_NONFINITE, jnp.where(over, FAULT_FORCE, FAULT_NONE)).astype(jnp.int32)
    hold = fault != FAULT_NONE
    return jnp.where(hold, p, p_des), jnp.where(hold, R, R_des), fault


def step_target(p, R, u, limits: SafetyLimits = SafetyLimits()):
    """Eq. 22 in step mode, base frame: the target (p', R') a delta u[:6] sets from the pose (p, R),
    each part clipped to its per-step safety limit (a blocked arm then presses with about
    K_p |delta| and never winds up)."""
    return p + clip_norm(u[:3], limits.max_translation), so3.exp(clip_norm(u[3:6], limits.max_rotation)) @ R


def ik(mx, d, qpos, slots, targets_world, iters: int = 12):
    """Damped least squares on the arms' joints from ``qpos`` towards world TCP poses (p, R), one
    per slot; ``d`` is any mjx.Data of the model (its qpos is replaced)."""

    def it(qpos, _):
        dd = mjx.com_pos(mx, mjx.kinematics(mx, d.replace(qpos=qpos)))
        for s, (pt, Rt) in zip(slots, targets_world):
            m = mjx_site_state(mx, dd, s.tcp)
            J = m.J[:, s.dadr]
            e = jnp.concatenate([pt - m.p, so3.log(Rt @ m.R.T)])
            dq = J.T @ jnp.linalg.solve(J @ J.T + 1e-4 * jnp.eye(6), e)
            qpos = qpos.at[s.qadr].add(dq)
        return qpos, None

    return jax.lax.scan(it, qpos, None, length=iters)[0]
