"""Measured end-effector state in simulation: pose, twist and Jacobian of a site; ids by name.

The controllers (robots/control.py) need p, R, v, omega and the 6 x n
Jacobian J = [J_p; J_r] of the controlled point, all in world axes (the arm
base is at the world origin in the standalone models). ``site_state`` reads
them from C MuJoCo, ``mjx_site_state`` from an MJX model/data pair (jit-able);
both return a ``TcpState`` with J over all nv dofs. ``in_base_frame``
and ``wrist_wrench`` re-express them as the arm reports them, on numpy or jax
arrays alike: ``ArmReader`` (C MuJoCo, here) and robots/mjx_arm.py (MJX) both
use them, so the simulated robot reads the same way on either path.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from .interface import TcpState
from .so3 import namespace


class Names:
    """Ids of a compiled model's named elements: ``Names(m).site("rim")``, ``.qpos("stopper")``.

    A missing name raises KeyError (mj_name2id's -1 would silently index the last element).
    """

    def __init__(self, m: mujoco.MjModel):
        self.m = m

    def id(self, kind: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(self.m, kind, name)
        if i < 0:
            raise KeyError(f"the model has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
        return i

    # n.body("stopper"), n.site("rim"), ...: one lookup per element kind
    body = functools.partialmethod(id, mujoco.mjtObj.mjOBJ_BODY)
    joint = functools.partialmethod(id, mujoco.mjtObj.mjOBJ_JOINT)
    site = functools.partialmethod(id, mujoco.mjtObj.mjOBJ_SITE)
    actuator = functools.partialmethod(id, mujoco.mjtObj.mjOBJ_ACTUATOR)
    sensor = functools.partialmethod(id, mujoco.mjtObj.mjOBJ_SENSOR)
    tendon = functools.partialmethod(id, mujoco.mjtObj.mjOBJ_TENDON)
    equality = functools.partialmethod(id, mujoco.mjtObj.mjOBJ_EQUALITY)

    def qpos(self, joint: str) -> int:
        """The joint's first qpos address (a free joint's 7 values start there)."""
        return int(self.m.jnt_qposadr[self.joint(joint)])

    def mocap(self, body: str) -> int:
        return int(self.m.body_mocapid[self.body(body)])


def arm_ids(m: mujoco.MjModel, arm) -> dict:
    """Ids of one mounted arm (robots.scene.MountedArm) in a compiled scene: base body, TCP site,
    joint qpos/dof addresses, motors; with an end effector also its actuators, the wrist F/T
    site, the body the sensor carries (``mount``) and the force/torque sensors' data addresses."""
    n, spec = Names(m), arm.spec
    jids = [n.joint(j) for j in spec.joint_names]
    ids = dict(
        base=n.body(spec.base_name),
        tcp=n.site(arm.tcp_site),
        qadr=np.array([m.jnt_qposadr[j] for j in jids]),
        dadr=np.array([m.jnt_dofadr[j] for j in jids]),
        motors=np.array([n.actuator(a) for a in spec.actuator_names]),
    )
    if arm.ee is not None:
        ft = n.site(arm.ft_site)
        ids.update(
            ee_act=np.array([n.actuator(a) for a in arm.ee_actuators]),
            ft=ft,
            mount=int(m.site_bodyid[ft]),
            f_adr=int(m.sensor_adr[n.sensor(arm.force_sensor)]),
            t_adr=int(m.sensor_adr[n.sensor(arm.torque_sensor)]),
        )
    return ids


def site_state(m: mujoco.MjModel, d: mujoco.MjData, site: int | str):
    """C MuJoCo; needs mj_kinematics + mj_comPos (mj_forward / mj_step do both)."""
    sid = Names(m).site(site) if isinstance(site, str) else site
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, sid)
    J = np.vstack([jp, jr])
    twist = J @ d.qvel
    return TcpState(d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy(), twist[:3], twist[3:], J)


def mjx_site_state(m, d, site_id: int):
    """MJX (jax) version of site_state, for physics substeps under jit."""
    import jax.numpy as jnp
    from mujoco import mjx

    p = d.site_xpos[site_id]
    jp, jr = mjx.jac(m, d, p, int(m.site_bodyid[site_id]))  # (nv, 3) each: transposed w.r.t. mj_jacSite
    J = jnp.concatenate([jp.T, jr.T], 0)
    twist = J @ d.qvel
    return TcpState(p, d.site_xmat[site_id].reshape(3, 3), twist[:3], twist[3:], J)


def in_base_frame(pb, Rb, s: TcpState, dofs) -> TcpState:
    """A site state measured in world axes (as site_state returns it) in the frame (pb, Rb) of an
    arm's base, J cut to the arm's dof columns ``dofs``; numpy or jax."""
    xp = namespace(Rb, s.J)
    Rt = Rb.T
    J = xp.concatenate([Rt @ s.J[:3], Rt @ s.J[3:]], 0)[:, dofs]
    return TcpState(Rt @ (s.p - pb), Rt @ s.R, Rt @ s.v, Rt @ s.omega, J)


def wrist_wrench(m, d, ft: int, f_adr: int, t_adr: int, mount: int, R_base):
    """External force and torque on the end effector at the wrist sensor, in the axes of R_base
    (the arm's base); C MuJoCo or MJX model/data alike.

    MuJoCo's force/torque sensors give what the flange exerts on the hand (in the sensor site
    frame ``ft``); the weight of the hand (the subtree of body ``mount``) is removed, the tare a
    real wrist sensor applies, and the sign flipped so a push on the tool reads as that push.
    Inertial loads of an accelerating hand remain, as on a real sensor.
    """
    xp = namespace(d.sensordata)
    Rs = d.site_xmat[ft].reshape(3, 3)
    f_flange = Rs @ d.sensordata[f_adr : f_adr + 3]
    t_flange = Rs @ d.sensordata[t_adr : t_adr + 3]
    mg = m.body_subtreemass[mount] * m.opt.gravity
    lever = d.subtree_com[mount] - d.site_xpos[ft]
    Rt = R_base.T
    return Rt @ -(f_flange + mg), Rt @ -(t_flange + xp.cross(lever, mg))


class ArmReader:
    """Ids of one mounted arm (robots.scene.MountedArm) in a compiled scene, and what they measure.

    Everything returned is in the arm's base frame, as a real arm reports it:
    TCP pose/twist/Jacobian, the external wrench at the wrist, the gripper or
    hand state; and it writes joint torques and end-effector commands.
    """

    def __init__(self, m: mujoco.MjModel, arm):
        self.m, self.arm, self.spec, self.ee = m, arm, arm.spec, arm.end_effector
        for k, v in arm_ids(m, arm).items():  # base, tcp, qadr, dadr, motors (+ ee_act, ft, ...)
            setattr(self, k, v)

    def _base(self, d):
        return d.xpos[self.base], d.xmat[self.base].reshape(3, 3)

    def tcp_state(self, d) -> TcpState:
        """The TCP's state in the base frame; J is 6 x arm dofs."""
        return in_base_frame(*self._base(d), site_state(self.m, d, self.tcp), self.dadr)

    def q(self, d):
        return d.qpos[self.qadr].copy(), d.qvel[self.dadr].copy()

    def bias(self, d):
        """Gravity + Coriolis joint torques of the arm's joints (what UR/Franka compensate)."""
        return d.qfrc_bias[self.dadr].copy()

    def wrench(self, d):
        """External force and torque on the end effector at the wrist sensor, base frame (wrist_wrench)."""
        if self.ee is None:
            return np.zeros(3), np.zeros(3)
        return wrist_wrench(self.m, d, self.ft, self.f_adr, self.t_adr, self.mount, self._base(d)[1])

    def gripper(self, d):
        return np.zeros(0) if self.ee is None else self.ee.state(self.m, d, self.arm.prefix)

    def set_torque(self, d, tau):
        d.ctrl[self.motors] = tau

    def set_ee(self, d, g):
        if self.ee is not None:
            d.ctrl[self.ee_act] = self.ee.ctrl(g)

    def set_home(self, d):
        d.qpos[self.qadr] = self.spec.home
        d.qvel[self.dadr] = 0.0
