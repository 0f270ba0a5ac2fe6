"""Universal Robots UR5e from the manufacturer's published DH and mass data.

Kinematics: UR's standard-DH table (robots/dh.py), joint angles equal the DH
thetas. Dynamics: UR's published link masses and centres of mass; each centre
of mass is published in DH frame i (the distal frame of link i) and is moved
here into the link's joint frame. UR publishes no inertia tensors, so each
link gets a solid-cylinder tensor of plausible size (approximate). Collision
geometry is capsules around the real link envelope (approximate).
"""

from __future__ import annotations

import math

import numpy as np

from ._xml import Pose
from .chain import ArmSpec, Link, cylinder_inertia, inertia6
from .dh import standard_dh_origin

PI = math.pi
D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
ALPHA = (PI / 2, 0.0, 0.0, PI / 2, -PI / 2, 0.0)
MASS = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
COM_DH = (
    (0.0, -0.02561, 0.00193),
    (0.2125, 0.0, 0.11336),
    (0.15, 0.0, 0.0265),
    (0.0, -0.0018, 0.01634),
    (0.0, 0.0018, 0.01634),
    (0.0, 0.0, -0.001159),
)
# (radius, length, axis in DH frame i) of the cylinder standing in for each link's inertia.
SHAPE = (
    (0.06, 0.15, "z"),
    (0.054, 0.425, "x"),
    (0.045, 0.392, "x"),
    (0.045, 0.12, "z"),
    (0.045, 0.12, "z"),
    (0.045, 0.04, "z"),
)
JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
LINKS = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
LIMIT = (2 * PI, 2 * PI, PI, 2 * PI, 2 * PI, 2 * PI)  # the elbow is limited to +-180 deg by self-collision
EFFORT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # size-3 and size-1 joints
VELOCITY = (PI,) * 6
# Capsules in each link's joint frame (z = joint axis). Shoulder and elbow
# offsets (0.138, -0.131 m along the joint-2/3 axes) are folded into d4 by DH.
CAPSULES = (
    (((0, 0, 0.07), (0, 0, 0.1625), 0.06), ((0, 0, 0.1625), (0, -0.12, 0.1625), 0.06)),
    (((0, 0, 0.138), (-0.425, 0, 0.138), 0.054),),
    (((0, 0, 0.02), (-0.3922, 0, 0.02), 0.045), ((0, 0, 0.007), (0, 0, 0.12), 0.05)),
    (((0, 0, 0.09), (0, 0, 0.1333), 0.04),),
    (((0, 0, 0.0), (0, 0, 0.0997), 0.04),),
    (((0, 0, 0.06), (0, 0, 0.093), 0.038),),
)
BASE_CAPSULES = (((0, 0, 0.0), (0, 0, 0.07), 0.075),)


def _links() -> tuple[Link, ...]:
    out = []
    for i in range(6):
        origin = Pose() if i == 0 else standard_dh_origin(D[i - 1], A[i - 1], ALPHA[i - 1])
        to_dh = standard_dh_origin(D[i], A[i], ALPHA[i]).matrix()  # link-i joint frame -> DH frame i
        com = to_dh @ np.array([*COM_DH[i], 1.0])
        R = to_dh[:3, :3]
        inertia = R @ cylinder_inertia(MASS[i], *SHAPE[i]) @ R.T
        out.append(
            Link(
                LINKS[i],
                JOINTS[i],
                origin,
                -LIMIT[i],
                LIMIT[i],
                EFFORT[i],
                VELOCITY[i],
                MASS[i],
                tuple(com[:3]),
                inertia6(inertia),
                CAPSULES[i],
                damping=0.5,
                armature=0.1,
            )
        )
    return tuple(out)


def ur5e() -> ArmSpec:
    return ArmSpec(
        name="ur5e",
        links=_links(),
        flange=standard_dh_origin(D[5], A[5], ALPHA[5]),
        base_capsules=BASE_CAPSULES,
        home=(0.0, -PI / 2, PI / 2, -PI / 2, -PI / 2, 0.0),
        notes="DH and link masses/COMs from Universal Robots; inertia tensors and capsules approximate.",
    )
