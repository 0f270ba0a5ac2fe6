"""A serial arm described once and written out as both MJCF and URDF.

Every link frame sits on its joint: the joint rotates the link about the
link frame's z axis, and ``Link.origin`` places that frame in the parent link
frame at q = 0. Both emitters read the same ``Link`` records (origin, inertia,
limits), so the MuJoCo model and the pinocchio model cannot drift apart;
tests/test_robots_kinematics.py checks that they agree.

What only MuJoCo needs (capsule collision geoms, armature, joint damping,
torque motors) is written to the MJCF alone; the URDF carries the kinematics,
inertias and limits pinocchio uses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ._xml import Fragment, Pose, mjcf_document, num, vec

Capsule = tuple[tuple[float, float, float], tuple[float, float, float], float]  # from, to, radius


@dataclass(frozen=True)
class Link:
    name: str
    joint: str
    origin: Pose  # parent link frame -> this link (joint) frame at q = 0
    lower: float
    upper: float
    effort: float  # peak joint torque, N m (motor ctrlrange)
    velocity: float  # rad/s (URDF limit; MuJoCo does not enforce it)
    mass: float
    com: tuple[float, float, float]  # in this link frame
    inertia: tuple[float, ...]  # ixx iyy izz ixy ixz iyz about the COM, link-frame axes
    capsules: tuple[Capsule, ...] = ()
    damping: float = 0.0
    armature: float = 0.0


def cylinder_inertia(m: float, r: float, length: float, axis: str) -> np.ndarray:
    """Solid cylinder about its COM, 3x3; used where manufacturers publish no tensor."""
    ia, ip = 0.5 * m * r * r, m * (3 * r * r + length * length) / 12.0
    d = {"x": (ia, ip, ip), "y": (ip, ia, ip), "z": (ip, ip, ia)}[axis]
    return np.diag(d)


def inertia6(I: np.ndarray) -> tuple[float, ...]:
    """3x3 tensor -> (ixx, iyy, izz, ixy, ixz, iyz), the order MJCF fullinertia uses."""
    return (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2])


@dataclass(frozen=True)
class ArmSpec:
    """One arm on a fixed base. ``prefix`` namespaces every emitted name."""

    name: str
    links: tuple[Link, ...]
    flange: Pose  # last link frame -> tool flange
    base_capsules: tuple[Capsule, ...] = ()
    home: tuple[float, ...] = ()  # a well-conditioned configuration
    prefix: str = ""
    notes: str = ""

    # -- names ------------------------------------------------------------
    def with_prefix(self, prefix: str) -> ArmSpec:
        return dataclasses.replace(self, prefix=prefix)

    @property
    def dof(self) -> int:
        return len(self.links)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.prefix + l.joint for l in self.links)

    @property
    def link_names(self) -> tuple[str, ...]:
        return tuple(self.prefix + l.name for l in self.links)

    @property
    def actuator_names(self) -> tuple[str, ...]:
        return tuple(n + "_tau" for n in self.joint_names)

    @property
    def base_name(self) -> str:
        return self.prefix + "base"

    @property
    def flange_site(self) -> str:
        return self.prefix + "flange"

    @property
    def lower(self) -> np.ndarray:
        return np.array([l.lower for l in self.links])

    @property
    def upper(self) -> np.ndarray:
        return np.array([l.upper for l in self.links])

    @property
    def effort(self) -> np.ndarray:
        return np.array([l.effort for l in self.links])

    @property
    def armature(self) -> np.ndarray:
        return np.array([l.armature for l in self.links])

    # -- MJCF -------------------------------------------------------------
    def _geoms(self, caps, indent: str) -> str:
        return "".join(
            f'{indent}<geom type="capsule" fromto="{vec(a)} {vec(b)}" size="{num(r)}" rgba="0.7 0.7 0.75 1"/>\n'
            for a, b, r in caps
        )

    def mjcf_fragment(self, mount: Pose = Pose(), ee=None) -> Fragment:
        """The arm as a fragment for a larger scene: base body at ``mount`` in its parent.

        With an end effector ``ee`` (see robots.end_effectors), it is attached
        at the flange in its own body ``<prefix>ee_mount``, which also holds the
        wrist force/torque site ``<prefix>ft`` (MuJoCo force/torque sensors
        measure what a body exerts on its parent, so the hand must be a child
        body of the flange) and the tool centre point site ``<prefix>tcp``.
        """
        p = self.prefix
        out = [f'    <body name="{self.base_name}" {mount.mjcf()}>\n', self._geoms(self.base_capsules, "      ")]
        ind = "      "
        for l in self.links:
            out.append(f'{ind}<body name="{p}{l.name}" {l.origin.mjcf()}>\n')
            ind += "  "
            out.append(
                f'{ind}<joint name="{p}{l.joint}" type="hinge" axis="0 0 1" '
                f'range="{num(l.lower)} {num(l.upper)}" damping="{num(l.damping)}" '
                f'armature="{num(l.armature)}"/>\n'
            )
            out.append(f'{ind}<inertial pos="{vec(l.com)}" mass="{num(l.mass)}" fullinertia="{vec(l.inertia)}"/>\n')
            out.append(self._geoms(l.capsules, ind))
        out.append(f'{ind}<site name="{self.flange_site}" {self.flange.mjcf()} size="0.005" rgba="1 0 0 1"/>\n')
        frag = Fragment()
        if ee is not None:
            out.append(
                f'{ind}<body name="{p}ee_mount" {self.flange.mjcf()}>\n'
                f'{ind}  <site name="{p}ft" size="0.004" rgba="0 1 0 1"/>\n'
                f'{ind}  <site name="{p}tcp" {ee.tcp.mjcf()} size="0.004" rgba="0 0 1 1"/>\n'
            )
            frag = ee.fragment(p, indent=ind + "  ")
            out.append(frag.body)
            out.append(f"{ind}</body>\n")
        for _ in self.links:
            ind = ind[:-2]
            out.append(f"{ind}</body>\n")
        out.append("    </body>\n")
        motors = [
            f'<motor name="{a}" joint="{j}" ctrlrange="{num(-l.effort)} {num(l.effort)}"/>'
            for a, j, l in zip(self.actuator_names, self.joint_names, self.links)
        ]
        return Fragment(
            "".join(out), frag.asset, frag.tendon, frag.equality, frag.contact, motors + frag.actuator, frag.sensor
        )

    def mjcf(self, ee=None, *, timestep: float = 0.002) -> str:
        """Standalone MJCF: the arm on a fixed base at the world origin, joint torque motors."""
        return mjcf_document(f"{self.prefix}{self.name}", "", self.mjcf_fragment(ee=ee), timestep=timestep)

    # -- URDF -------------------------------------------------------------
    def urdf(self) -> str:
        """URDF of the same chain for pinocchio; the flange is a fixed frame named flange_site."""
        p = self.prefix
        out = [f'<?xml version="1.0"?>\n<robot name="{p}{self.name}">\n  <link name="{self.base_name}"/>\n']
        parent = self.base_name
        for l in self.links:
            ixx, iyy, izz, ixy, ixz, iyz = (num(v) for v in l.inertia)
            out.append(
                f'  <link name="{p}{l.name}">\n    <inertial>\n      <origin xyz="{vec(l.com)}" rpy="0 0 0"/>\n'
                f'      <mass value="{num(l.mass)}"/>\n'
                f'      <inertia ixx="{ixx}" iyy="{iyy}" izz="{izz}" ixy="{ixy}" ixz="{ixz}" iyz="{iyz}"/>\n'
                f"    </inertial>\n  </link>\n"
                f'  <joint name="{p}{l.joint}" type="revolute">\n    <parent link="{parent}"/>\n'
                f'    <child link="{p}{l.name}"/>\n    {l.origin.urdf()}\n    <axis xyz="0 0 1"/>\n'
                f'    <limit lower="{num(l.lower)}" upper="{num(l.upper)}" effort="{num(l.effort)}" '
                f'velocity="{num(l.velocity)}"/>\n  </joint>\n'
            )
            parent = p + l.name
        out.append(
            f'  <link name="{self.flange_site}"/>\n  <joint name="{self.flange_site}_joint" type="fixed">\n'
            f'    <parent link="{parent}"/>\n    <child link="{self.flange_site}"/>\n'
            f"    {self.flange.urdf()}\n  </joint>\n</robot>\n"
        )
        return "".join(out)

    # -- plain-numpy kinematics (used for checks and by the scene builder) --
    def flange_pose(self, q) -> np.ndarray:
        """4x4 base -> flange at joint positions q, by chaining the link records."""
        T = np.eye(4)
        for l, qi in zip(self.links, np.asarray(q, float)):
            c, s = np.cos(qi), np.sin(qi)
            Rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
            T = T @ l.origin.matrix() @ Rz
        return T @ self.flange.matrix()
