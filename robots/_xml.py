"""Helpers shared by the MJCF and URDF emitters.

Fixed transforms are stored once, as URDF-style (xyz, rpy), and written to
MJCF as (pos, quat) computed from the same numbers, so the two files describe
the same geometry to machine precision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def num(x: float) -> str:
    """Shortest text that reads back as the same double (both parsers use strtod)."""
    x = float(x)
    return "0" if x == 0.0 else repr(x)


def vec(v) -> str:
    return " ".join(num(x) for x in v)


def rpy_matrix(rpy) -> np.ndarray:
    """URDF convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_quat(rpy) -> tuple[float, float, float, float]:
    """(w, x, y, z) of qz(yaw) * qy(pitch) * qx(roll), the same rotation as rpy_matrix."""
    r, p, y = (0.5 * float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


@dataclass(frozen=True)
class Pose:
    """A fixed transform parent -> child: translation xyz, then rotation rpy."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def mjcf(self) -> str:
        s = f'pos="{vec(self.xyz)}"'
        if any(a != 0.0 for a in self.rpy):
            s += f' quat="{vec(rpy_quat(self.rpy))}"'
        return s

    def urdf(self) -> str:
        return f'<origin xyz="{vec(self.xyz)}" rpy="{vec(self.rpy)}"/>'

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = rpy_matrix(self.rpy)
        T[:3, 3] = self.xyz
        return T


@dataclass
class Fragment:
    """MJCF pieces that live in different top-level sections of one model.

    ``body`` goes inside a parent body (or the worldbody); the rest go into
    the sections of the same name. Fragments add, so a scene is a sum of parts.
    """

    body: str = ""
    asset: list[str] = field(default_factory=list)
    tendon: list[str] = field(default_factory=list)
    equality: list[str] = field(default_factory=list)
    contact: list[str] = field(default_factory=list)
    actuator: list[str] = field(default_factory=list)
    sensor: list[str] = field(default_factory=list)

    SECTIONS = ("asset", "tendon", "equality", "contact", "actuator", "sensor")

    def __add__(self, other: Fragment) -> Fragment:
        return Fragment(self.body + other.body, *(getattr(self, s) + getattr(other, s) for s in self.SECTIONS))

    def sections(self) -> str:
        out = []
        for s in self.SECTIONS:
            items = getattr(self, s)
            if items:
                out.append(f"  <{s}>\n" + "".join(f"    {i}\n" for i in items) + f"  </{s}>")
        return "\n".join(out)


# Collision bitmasks. Robot geoms (arm links, grippers, hands) never collide
# with each other: the capsule hulls overlap at the joints by construction,
# and a real arm's self-collision is guarded by its controller, not by contact.
# They do collide with the world (table, task objects), and world geoms
# collide with each other.
ROBOT_CONTACT = 'contype="2" conaffinity="1"'
WORLD_CONTACT = 'contype="1" conaffinity="3"'


def mjcf_document(model: str, world: str, parts: Fragment, *, timestep: float = 0.002, head: str = "") -> str:
    """A complete MJCF file around a worldbody string and the sections of ``parts``; ``head`` goes first."""
    return f"""<mujoco model="{model}">{head}
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{num(timestep)}" integrator="implicitfast"/>
  <default>
    <geom {ROBOT_CONTACT} condim="3" friction="1 0.005 0.0001"/>
  </default>
  <worldbody>
{world}{parts.body}
  </worldbody>
{parts.sections()}
</mujoco>
"""
