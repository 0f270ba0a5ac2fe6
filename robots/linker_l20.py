"""LinkerHand L20 dexterous hand, simplified to what pinch-and-squeeze tasks need.

Simplified (stated plainly): five digits of capsule phalanges with
approximate dimensions and masses; each finger has one actuated flexion joint
at the knuckle and one distal joint coupled to it by an equality constraint
(standing in for the real hand's linkage); finger abduction is fixed. The
thumb has an actuated rotation (swinging it in front of the palm to oppose
the fingers), an actuated flexion and a coupled distal joint. That gives six
commands (``cmd_names``), all position servos with torque limits, normalised
so 0 is the open hand and 1 the fully flexed joint. The real L20 has more
joints (including finger abduction) and different transmissions.

Hand frame = flange frame: z out of the flange along the fingers, the palm
facing -y, the thumb on the +x side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._xml import WORLD_CONTACT, Fragment, Pose, mjcf_document, num, vec

FINGERS = (("index", 0.027, 0.047), ("middle", 0.009, 0.052), ("ring", -0.009, 0.048), ("little", -0.027, 0.04))
PALM = (0.04, 0.012, 0.05)  # half sizes
FLEX_MAX = 1.6  # knuckle flexion range, rad
COUPLING = 1.0  # distal angle = COUPLING * knuckle angle
THUMB_ROT_MAX = 1.5


@dataclass(frozen=True)
class LinkerL20:
    kp: float = 3.0  # servo stiffness, N m/rad
    torque: float = 1.5  # servo torque limit, N m
    mass: float = 0.9

    name = "linker_l20"
    cmd_names = ("thumb_rot", "thumb_flex", "index_flex", "middle_flex", "ring_flex", "little_flex")

    @property
    def ranges(self) -> np.ndarray:
        return np.array([THUMB_ROT_MAX, FLEX_MAX, FLEX_MAX, FLEX_MAX, FLEX_MAX, FLEX_MAX])

    @property
    def tcp(self) -> Pose:
        """Flange -> TCP: in front of the palm, where thumb and index tips meet in a pinch."""
        return Pose((0.032, -0.027, 0.092))

    def joint_ctrl(self, g):
        """Normalised commands in [0, 1]^6 -> servo joint targets in radians."""
        return np.asarray(g) * self.ranges

    def _phalanx(self, p, name, length, radius, axis, rng, mass, ind, close=True):
        """Open a body with one hinge and a capsule along +z; the caller closes it."""
        I = mass * (3 * radius**2 + length**2) / 12
        return (
            f'{ind}<joint name="{p}{name}" type="hinge" axis="{vec(axis)}" range="{num(rng[0])} {num(rng[1])}" '
            f'damping="0.05" armature="0.001"/>\n'
            f'{ind}<inertial pos="0 0 {num(length / 2)}" mass="{num(mass)}" '
            f'diaginertia="{num(I)} {num(I)} {num(mass * radius**2 / 2)}"/>\n'
            f'{ind}<geom name="{p}{name}" type="capsule" fromto="0 0 0 0 0 {num(length)}" size="{num(radius)}" '
            f'friction="1.2 0.01 0.0001" rgba="0.85 0.8 0.75 1"/>\n'
        )

    def fragment(self, prefix: str = "", indent: str = "    ") -> Fragment:
        p, i = prefix + "l20_", indent
        hx, hy, hz = PALM
        palm_mass = self.mass - 0.2
        b = [
            f'{i}<body name="{p}palm">\n',
            f'{i}  <inertial pos="0 0 {num(hz)}" mass="{num(palm_mass)}" diaginertia="'
            f"{num(palm_mass * (hy**2 + hz**2) / 3)} {num(palm_mass * (hx**2 + hz**2) / 3)} "
            f'{num(palm_mass * (hx**2 + hy**2) / 3)}"/>\n',
            f'{i}  <geom name="{p}palm" type="box" size="{vec(PALM)}" pos="0 0 {num(hz)}" rgba="0.3 0.3 0.3 1"/>\n',
        ]
        eq, act = [], []
        flex = (0.0, FLEX_MAX)
        for name, x, length in FINGERS:
            b.append(f'{i}  <body name="{p}{name}_prox" pos="{num(x)} 0 {num(2 * hz)}">\n')
            b.append(self._phalanx(p, f"{name}_flex", 0.55 * length, 0.008, (1, 0, 0), flex, 0.02, i + "    "))
            b.append(f'{i}    <body name="{p}{name}_dist" pos="0 0 {num(0.55 * length)}">\n')
            b.append(
                self._phalanx(
                    p, f"{name}_dist", 0.45 * length, 0.007, (1, 0, 0), (0.0, COUPLING * FLEX_MAX), 0.015, i + "      "
                )
            )
            b.append(f"{i}    </body>\n{i}  </body>\n")
            eq.append(f'<joint joint1="{p}{name}_dist" joint2="{p}{name}_flex" polycoef="0 {num(COUPLING)} 0 0 0"/>')
        # Thumb: a metacarpal that swings about the palm's long axis from the palm's
        # side (rot = 0) to in front of it (rot = max), then a flexing two-phalanx digit.
        b.append(f'{i}  <body name="{p}thumb_meta" pos="{num(hx - 0.005)} {num(-hy)} 0.03">\n')
        b.append(
            self._phalanx(p, "thumb_rot", 0.03, 0.01, (0, 0, -1), (0.0, THUMB_ROT_MAX), 0.03, i + "    ").replace(
                'fromto="0 0 0 0 0 0.03"', 'fromto="0 0 0 0.025 0 0.02"'
            )
        )
        b.append(f'{i}    <body name="{p}thumb_prox" {Pose((0.025, 0.0, 0.02), (0.0, 0.7, 0.0)).mjcf()}>\n')
        b.append(self._phalanx(p, "thumb_flex", 0.035, 0.009, (0, -1, 0), (0.0, FLEX_MAX), 0.02, i + "      "))
        b.append(f'{i}      <body name="{p}thumb_dist" pos="0 0 0.035">\n')
        b.append(
            self._phalanx(p, "thumb_dist", 0.03, 0.008, (0, -1, 0), (0.0, COUPLING * FLEX_MAX), 0.015, i + "        ")
        )
        b.append(f"{i}      </body>\n{i}    </body>\n{i}  </body>\n{i}</body>\n")
        eq.append(f'<joint joint1="{p}thumb_dist" joint2="{p}thumb_flex" polycoef="0 {num(COUPLING)} 0 0 0"/>')
        for c, r in zip(self.cmd_names, self.ranges):
            act.append(
                f'<position name="{p}{c}" joint="{p}{c}" kp="{num(self.kp)}" ctrlrange="0 {num(r)}" '
                f'forcerange="{num(-self.torque)} {num(self.torque)}"/>'
            )
        return Fragment("".join(b), equality=eq, actuator=act)

    def actuator_names(self, prefix: str = "") -> tuple[str, ...]:
        return tuple(f"{prefix}l20_{c}" for c in self.cmd_names)

    def ctrl(self, g):
        """Normalised commands -> actuator ctrl values, in actuator_names order."""
        return self.joint_ctrl(g)

    def state(self, m, d, prefix: str = ""):
        """Normalised actuated joint positions read from a MuJoCo model/data."""
        import mujoco

        q = [
            d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{prefix}l20_{c}")]]
            for c in self.cmd_names
        ]
        return np.asarray(q) / self.ranges

    def mjcf(self, extra_world: str = "") -> str:
        """Standalone: the hand hanging from a fixed mount, fingers down, over a floor."""
        frag = self.fragment(indent="      ")
        mount = Pose((0, 0, 0.5), (3.141592653589793, 0, 0))
        frag.body = f'    <body name="mount" {mount.mjcf()}>\n{frag.body}    </body>\n'
        floor = f'    <geom name="floor" type="plane" size="1 1 0.1" {WORLD_CONTACT}/>\n'
        return mjcf_document(self.name, floor + extra_world, frag)
