"""Forward kinematics of the slave TCP and the geometry of the scaled isomorphic master.

The master of Fig. 6 has the UR5e's joint topology and axes with every link
length multiplied by one task-specific scale factor s. A uniformly scaled
chain reaches, at the same joint angles, the same orientations and s times
the positions (about the base), which is why joint angles map one to one
without inverse kinematics; ``scaled_spec`` builds that chain from the
slave's ArmSpec so the simulated master and the slave cannot disagree on
axes or joint order.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from .. import get, get_end_effector, so3
from .._xml import Pose
from ..chain import ArmSpec

SCALE_RANGE = (0.2, 2.0)  # a printed master from a fifth to twice the slave's size


def check_scale(scale: float) -> float:
    s = float(scale)
    lo, hi = SCALE_RANGE
    if not (np.isfinite(s) and lo <= s <= hi):
        raise ValueError(f"master scale factor must be in [{lo}, {hi}], got {scale!r}")
    return s


def _scale_pose(p: Pose, s: float) -> Pose:
    return Pose(tuple(s * np.asarray(p.xyz)), p.rpy)


def scaled_spec(spec: ArmSpec, scale: float, name: str = "master", density_ratio: float = 1.0) -> ArmSpec:
    """The same chain with lengths x s: a geometrically similar body (masses x r s^3, inertias x r s^5).

    ``density_ratio`` r is the master's mean density relative to the slave's
    (a printed master with hobby servos is far lighter than a steel arm).
    """
    s = check_scale(scale)
    if not (np.isfinite(density_ratio) and density_ratio > 0):
        raise ValueError(f"density_ratio must be positive, got {density_ratio}")
    r = float(density_ratio)
    links = tuple(
        dataclasses.replace(
            l,
            origin=_scale_pose(l.origin, s),
            com=tuple(s * np.asarray(l.com)),
            mass=l.mass * r * s**3,
            inertia=tuple(r * s**5 * np.asarray(l.inertia)),
            capsules=tuple((tuple(s * np.asarray(a)), tuple(s * np.asarray(b)), s * r) for a, b, r in l.capsules),
        )
        for l in spec.links
    )
    base = tuple((tuple(s * np.asarray(a)), tuple(s * np.asarray(b)), s * r) for a, b, r in spec.base_capsules)
    return dataclasses.replace(spec, name=name, links=links, flange=_scale_pose(spec.flange, s), base_capsules=base)


def tcp_offset(ee: str | None) -> np.ndarray:
    """4x4 flange -> TCP of an end effector (identity without one)."""
    return np.eye(4) if ee is None else get_end_effector(ee).tcp.matrix()


class SlaveKinematics:
    """TCP pose of the slave arm in its base frame at given joint angles (a standalone MuJoCo model).

    The model is the same MJCF fragment robots.scene mounts, so its TCP site
    is the one envs/ and robots.sim read.
    """

    def __init__(self, arm: str = "ur5e", ee: str | None = "pgi_140_80"):
        self.spec = get(arm)
        self.ee = ee
        self.m = mujoco.MjModel.from_xml_string(self.spec.mjcf(ee=None if ee is None else get_end_effector(ee)))
        self.d = mujoco.MjData(self.m)
        site = "tcp" if ee else self.spec.flange_site
        self.site = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, site)
        jids = [mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in self.spec.joint_names]
        self.qadr = np.array([self.m.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([self.m.jnt_dofadr[j] for j in jids])
        self.dof = self.spec.dof

    def check_q(self, q, name: str = "joint angles") -> np.ndarray:
        q = np.asarray(q, float)
        if q.shape != (self.dof,):
            raise ValueError(f"{name} must have shape ({self.dof},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{name} are not finite: {q.tolist()}")
        lo, hi = self.spec.lower, self.spec.upper
        bad = np.flatnonzero((q < lo) | (q > hi))
        if len(bad):
            raise ValueError(
                f"{name} outside the {self.spec.name} limits at joints {bad.tolist()}: "
                f"{q[bad].tolist()} not in {lo[bad].tolist()}..{hi[bad].tolist()}"
            )
        return q

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(p (3,), R (3, 3)) of the TCP in the base frame."""
        self.d.qpos[self.qadr] = self.check_q(q)
        mujoco.mj_kinematics(self.m, self.d)
        return self.d.site_xpos[self.site].copy(), self.d.site_xmat[self.site].reshape(3, 3).copy()

    def jacobian(self, q) -> np.ndarray:
        """6 x dof TCP Jacobian [J_p; J_r] in the base frame."""
        self.fk(q)
        mujoco.mj_comPos(self.m, self.d)
        jp, jr = np.zeros((3, self.m.nv)), np.zeros((3, self.m.nv))
        mujoco.mj_jacSite(self.m, self.d, jp, jr, self.site)
        return np.vstack([jp, jr])[:, self.dadr]

    def ik(self, p, R, q0, iters: int = 50, tol: float = 1e-9) -> np.ndarray:
        """Damped least squares to a TCP pose from q0. For scripting an operator's intent, not the mapping."""
        q = self.check_q(q0).copy()
        for _ in range(iters):
            pc, Rc = self.fk(q)
            e = np.concatenate([np.asarray(p) - pc, so3.log(np.asarray(R) @ Rc.T)])
            if e @ e < tol * tol:
                break
            J = self.jacobian(q)
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
        return q
