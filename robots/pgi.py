"""DH-Robotics PGI-140-80 electric parallel gripper (approximate geometry).

Published ratings used here: 80 mm total stroke (40 mm per jaw) and a
gripping force adjustable from 40 to 140 N per jaw. Housing size and masses
are approximate. The two jaws slide on mirrored joints kept equal by an
equality constraint; one position servo acts on a fixed tendon whose length
is the opening width, so the servo's force limit is the force per jaw (a
tendon force F pushes each jaw with F). Strong passive damping stands in for
the non-backdrivable drive and bounds the closing speed (full stroke in about
0.33 s at 140 N and 1 s at 40 N).

Command and state convention: g in [0, 1] is closure, 0 fully open
(80 mm) and 1 fully closed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._xml import WORLD_CONTACT, Fragment, Pose, mjcf_document, num

STROKE = 0.080
FORCE_RANGE = (40.0, 140.0)
# Stiff pads: a 2 ms step allows a 4 ms contact time constant, which keeps the
# squeeze at 140 N to under a millimetre of penetration per jaw.
PAD_CONTACT = 'solref="0.004 1" solimp="0.95 0.99 0.001"'


@dataclass(frozen=True)
class PGI14080:
    force: float = 140.0  # per-jaw force limit, N
    kp: float = 10000.0  # servo stiffness on the opening width, N/m
    damping: float = 1000.0  # jaw joint damping, N s/m (closing speed ~ force / damping)
    housing: tuple[float, float, float] = (0.0315, 0.0475, 0.07)  # half sizes, m
    finger: tuple[float, float, float] = (0.01, 0.006, 0.025)  # half sizes, m
    mass: float = 1.0

    name = "pgi_140_80"
    cmd_names = ("gripper",)

    def __post_init__(self):
        lo, hi = FORCE_RANGE
        if not lo <= self.force <= hi:
            raise ValueError(f"PGI-140-80 force must be in [{lo}, {hi}] N, got {self.force}")

    @property
    def tcp(self) -> Pose:
        """Flange -> TCP: on the jaw axis, halfway along the fingertips."""
        return Pose((0.0, 0.0, 2 * self.housing[2] + self.finger[2]))

    def width_ctrl(self, g):
        """Closure command g in [0, 1] -> servo target opening width in metres."""
        return (1.0 - np.asarray(g)) * STROKE

    def closure(self, width):
        """Measured opening width (tendon length) -> closure state g in [0, 1]."""
        return 1.0 - np.asarray(width) / STROKE

    def fragment(self, prefix: str = "", indent: str = "    ") -> Fragment:
        p, i = prefix + "pgi_", indent
        hx, hy, hz = self.housing
        fx, fy, fz = self.finger
        fm = 0.05
        finger_I = f"{num(fm * (fy**2 + fz**2) / 3)} {num(fm * (fx**2 + fz**2) / 3)} {num(fm * (fx**2 + fy**2) / 3)}"
        body = [
            f'{i}<body name="{p}housing">\n',
            f'{i}  <inertial pos="0 0 {num(hz)}" mass="{num(self.mass - 2 * fm)}" '
            f'diaginertia="{num(self.mass * (hy**2 + hz**2) / 3)} {num(self.mass * (hx**2 + hz**2) / 3)} '
            f'{num(self.mass * (hx**2 + hy**2) / 3)}"/>\n',
            f'{i}  <geom name="{p}housing" type="box" size="{num(hx)} {num(hy)} {num(hz)}" pos="0 0 {num(hz)}" '
            f'rgba="0.25 0.25 0.28 1"/>\n',
        ]
        for side, sgn in (("left", 1), ("right", -1)):
            body += [
                f'{i}  <body name="{p}{side}" pos="0 {num(sgn * fy)} {num(2 * hz + fz)}">\n',
                f'{i}    <joint name="{p}{side}" type="slide" axis="0 {sgn} 0" range="0 {num(STROKE / 2)}" '
                f'damping="{num(self.damping)}" armature="0.1"/>\n',
                f'{i}    <inertial pos="0 0 0" mass="{num(fm)}" diaginertia="{finger_I}"/>\n',
                f'{i}    <geom name="{p}{side}_pad" type="box" size="{num(fx)} {num(fy)} {num(fz)}" '
                f'friction="1.2 0.01 0.0001" {PAD_CONTACT} rgba="0.6 0.6 0.65 1"/>\n',
                f"{i}  </body>\n",
            ]
        body.append(f"{i}</body>\n")
        return Fragment(
            "".join(body),
            tendon=[
                f'<fixed name="{p}width"><joint joint="{p}left" coef="1"/><joint joint="{p}right" coef="1"/></fixed>'
            ],
            equality=[f'<joint joint1="{p}left" joint2="{p}right" polycoef="0 1 0 0 0"/>'],
            actuator=[
                f'<position name="{p}width" tendon="{p}width" kp="{num(self.kp)}" ctrlrange="0 {num(STROKE)}" '
                f'forcerange="{num(-self.force)} {num(self.force)}"/>'
            ],
        )

    def actuator_names(self, prefix: str = "") -> tuple[str, ...]:
        return (prefix + "pgi_width",)

    def ctrl(self, g):
        """Normalised command(s) -> actuator ctrl values, in actuator_names order."""
        return np.atleast_1d(self.width_ctrl(g))

    def state(self, m, d, prefix: str = ""):
        """Normalised state (closure) read from a MuJoCo model/data."""
        import mujoco

        t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, prefix + "pgi_width")
        return np.atleast_1d(self.closure(d.ten_length[t]))

    def mjcf(self, extra_world: str = "") -> str:
        """Standalone: the gripper hanging from a fixed mount, jaws pointing down, over a floor."""
        mount = Pose((0, 0, 0.5), (3.141592653589793, 0, 0))
        frag = self.fragment(indent="      ")
        frag.body = f'    <body name="mount" {mount.mjcf()}>\n{frag.body}    </body>\n'
        floor = f'    <geom name="floor" type="plane" size="1 1 0.1" {WORLD_CONTACT}/>\n'
        return mjcf_document(self.name, floor + extra_world, frag)
