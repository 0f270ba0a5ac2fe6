"""Franka Research 3 from Franka's published (Craig / modified-DH) kinematics.

Kinematics and joint position, velocity and torque limits are Franka's
published FR3 values; the link frames are the DH frames, as in Franka's own
descriptions. Masses and centres of mass follow the published dynamic
identification of the closely related Panda arm (Gaz et al., RA-L 2019);
inertia tensors are solid-cylinder approximations. Collision geometry is
capsules around the link envelope (approximate).
"""

from __future__ import annotations

import math

from .chain import ArmSpec, Link, cylinder_inertia, inertia6
from .dh import craig_dh_origin

PI = math.pi
A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
ALPHA = (0.0, -PI / 2, PI / 2, PI / 2, -PI / 2, PI / 2, PI / 2)
D_FLANGE = 0.107
Q_MIN = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)
Q_MAX = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)
DQ_MAX = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)
TAU_MAX = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
MASS = (4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522)
COM = (
    (0.003875, 0.002081, -0.04762),
    (-0.003141, -0.02872, 0.003495),
    (0.027518, 0.039252, -0.066502),
    (-0.05317, 0.104419, 0.027454),
    (-0.011953, 0.041065, -0.038437),
    (0.060149, -0.014117, -0.010517),
    (0.010517, -0.004252, 0.061597),
)
SHAPE = (
    (0.06, 0.19, "z"),
    (0.06, 0.12, "y"),
    (0.06, 0.15, "z"),
    (0.055, 0.12, "y"),
    (0.055, 0.26, "z"),
    (0.05, 0.1, "x"),
    (0.045, 0.08, "z"),
)
CAPSULES = (
    (((0, 0, -0.19), (0, 0, -0.02), 0.06),),
    (((0, 0, -0.05), (0, 0, 0.05), 0.06), ((0, 0, 0), (0, -0.15, 0), 0.06)),
    (((0, 0, -0.15), (0, 0, 0), 0.06), ((0, 0, 0), (0.0825, 0, 0), 0.055)),
    (((0, 0, -0.04), (0, 0, 0.04), 0.055), ((0, 0, 0), (-0.0825, 0.12, 0), 0.055)),
    (((0, 0, -0.26), (0, 0, -0.02), 0.055), ((0, 0.08, -0.1), (0, 0.08, -0.03), 0.03)),
    (((0, 0, -0.03), (0, 0, 0.03), 0.05), ((0, 0, 0), (0.088, 0, 0), 0.045)),
    (((0, 0, -0.01), (0, 0, 0.08), 0.045),),
)
BASE_CAPSULES = (((0, 0, 0.0), (0, 0, 0.1), 0.09),)


def _links() -> tuple[Link, ...]:
    return tuple(
        Link(
            f"link{i + 1}",
            f"joint{i + 1}",
            craig_dh_origin(A[i], D[i], ALPHA[i]),
            Q_MIN[i],
            Q_MAX[i],
            TAU_MAX[i],
            DQ_MAX[i],
            MASS[i],
            COM[i],
            inertia6(cylinder_inertia(MASS[i], *SHAPE[i])),
            CAPSULES[i],
            damping=0.5,
            armature=0.1 if i < 4 else 0.05,
        )
        for i in range(7)
    )


def fr3() -> ArmSpec:
    return ArmSpec(
        name="fr3",
        links=_links(),
        flange=craig_dh_origin(0.0, D_FLANGE, 0.0),
        base_capsules=BASE_CAPSULES,
        home=(0.0, -PI / 4, 0.0, -3 * PI / 4, 0.0, PI / 2, PI / 4),
        notes="Craig DH, limits from Franka; masses/COMs from the Panda identification; inertias approximate.",
    )
