"""Scenes for envs/: arms with end effectors, cameras, wrist F/T sensors, a table and task objects.

``build_scene`` writes one MJCF document; ``platform`` gives the paper's four
hardware set-ups (Section IV-A): UR5e + PGI-140-80, UR5e + LinkerHand L20,
two UR5e with PGI-140-80, and FR3 + PGI-140-80, each single-arm one with a
wrist and an external camera, the dual-arm one with two wrist cameras and one
external camera. Arm bases stand on the table top; positions are in metres
in the world frame, whose origin is on the floor under the table centre.

Names in the model, for an arm mounted with prefix P: joints and motors
from ``ArmSpec`` (with P), sites ``P flange``, ``P tcp`` and ``P ft``, sensors
``P ft_force`` / ``P ft_torque`` (at the flange, in the ``P ft`` site frame),
camera ``P wrist_cam``; the table top geom is ``table``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from . import get, get_end_effector
from ._xml import WORLD_CONTACT, Fragment, Pose, mjcf_document, num, vec
from .chain import ArmSpec


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF ``xyaxes`` for a camera at ``pos`` looking at ``target`` (cameras look along their -z)."""
    pos, target, up = (np.asarray(a, float) for a in (pos, target, up))
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-9:  # looking along ``up``: any perpendicular will do
        x = np.cross((1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0), z)
    x /= np.linalg.norm(x)
    return vec(np.concatenate([x, np.cross(z, x)]))


@dataclass(frozen=True)
class Camera:
    name: str
    pos: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float = 58.0  # degrees, a typical RGB-D camera's vertical field

    def mjcf(self, up=(0.0, 0.0, 1.0)) -> str:
        return (
            f'<camera name="{self.name}" mode="fixed" pos="{vec(self.pos)}" '
            f'xyaxes="{look_at(self.pos, self.target, up)}" fovy="{num(self.fovy)}"/>'
        )


@dataclass(frozen=True)
class MountedArm:
    """One arm in a scene: which spec and end effector, where its base stands, what it is called."""

    arm: str = "ur5e"
    ee: str | None = "pgi_140_80"
    prefix: str = ""
    base_xyz: tuple[float, float, float] = (0.0, -0.35, 0.0)  # on the table top, relative to its centre
    base_yaw: float = -np.pi / 2  # a UR5e at home then reaches over the table, towards +y
    wrist_camera: bool = True

    @property
    def spec(self) -> ArmSpec:
        return get(self.arm, prefix=self.prefix)

    @property
    def end_effector(self):
        return None if self.ee is None else get_end_effector(self.ee)

    # names in the built model
    @property
    def tcp_site(self) -> str:
        return self.prefix + ("tcp" if self.ee else "flange")

    @property
    def ft_site(self) -> str:
        return self.prefix + "ft"

    @property
    def force_sensor(self) -> str:
        return self.prefix + "ft_force"

    @property
    def torque_sensor(self) -> str:
        return self.prefix + "ft_torque"

    @property
    def wrist_camera_name(self) -> str:
        return self.prefix + "wrist_cam"

    @property
    def ee_actuators(self) -> tuple[str, ...]:
        return () if self.ee is None else self.end_effector.actuator_names(self.prefix)


@dataclass(frozen=True)
class Table:
    size: tuple[float, float] = (1.2, 0.8)  # top, x by y
    height: float = 0.75
    thickness: float = 0.04

    def mjcf(self) -> str:
        hx, hy, t = self.size[0] / 2, self.size[1] / 2, self.thickness / 2
        return (
            f'    <geom name="table" type="box" size="{num(hx)} {num(hy)} {num(t)}" '
            f'pos="0 0 {num(self.height - t)}" rgba="0.55 0.45 0.35 1" {WORLD_CONTACT}/>\n'
        )


@dataclass
class Scene:
    xml: str
    arms: tuple[MountedArm, ...]
    table: Table
    cameras: tuple[str, ...] = field(default_factory=tuple)  # every camera, wrist cameras first


@dataclass(frozen=True)
class WristMount:
    """A wrist camera on a bracket at the flange, as a RealSense D405 is mounted (87 x 58 deg field).

    ``offset_mm``: the optical centre in flange coordinates (x, y off the tool axis; z along it,
    towards the fingertips). ``pitch_deg``: the optical axis tilted from the tool axis towards it,
    so the camera looks past the fingertips at what they approach (rim, socket, neck, slot) and
    the housing stays behind and beside it. The same mount is meant for a real robot's camera.
    """

    offset_mm: tuple[float, float, float]
    pitch_deg: float
    fovy: float = 58.0

    def camera(self, name: str) -> str:
        pos = np.asarray(self.offset_mm, float) / 1000.0
        a = np.deg2rad(self.pitch_deg)
        out = np.array([pos[0], pos[1], 0.0]) / max(np.hypot(pos[0], pos[1]), 1e-9)  # away from the axis
        target = pos + np.cos(a) * np.array([0.0, 0.0, 1.0]) - np.sin(a) * out
        # image "up" = away from the tool axis, so the fingertips appear in the lower half
        return Camera(name, tuple(pos), tuple(target), self.fovy).mjcf(up=tuple(out))


# Per end effector: the bracket puts the camera 25 mm outside the housing's face that the jaws do
# not move across (so it sees between them), near the housing's tip, pitched so the fingertips
# sit in the lower part of the frame.
WRIST_MOUNTS = {
    "pgi_140_80": WristMount(offset_mm=(57.0, 0.0, 125.0), pitch_deg=30.0),
    "linker_l20": WristMount(offset_mm=(0.0, 75.0, 60.0), pitch_deg=30.0),
}


def _wrist_camera(arm: MountedArm) -> str:
    """The wrist camera of ``arm`` on its end effector's bracket (``WRIST_MOUNTS``), flange coordinates."""
    return WRIST_MOUNTS[arm.ee].camera(arm.wrist_camera_name)


def external_camera(
    target,
    distance: float = 0.7,
    azimuth_deg: float = 35.0,
    elevation_deg: float = 45.0,
    fovy: float = 48.0,
    name: str = "external",
) -> Camera:
    """A fixed lab camera ``distance`` m from ``target`` (world), across the table from the arms
    (azimuth from +y towards +x, elevation above the table plane): the task's objects and the TCP
    together, not the whole arm."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    t = np.asarray(target, float)
    pos = t + distance * np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    return Camera(name, tuple(np.round(pos, 4)), tuple(t), fovy)


def build_scene(
    arms: Sequence[MountedArm],
    *,
    objects: str | Fragment = "",
    cameras: Sequence[Camera] | None = None,
    table: Table = Table(),
    timestep: float = 0.002,
    name: str = "scene",
    work_area=(-0.06, 0.09, 0.14),
    external_distance: float | None = None,
) -> Scene:
    """One MJCF scene. ``objects`` is MJCF for the task (worldbody elements, or a Fragment with sections);
    ``work_area`` (m, relative to the table top's centre) is where the external camera looks, from
    ``external_distance`` m (default 0.7, 0.9 for two arms: both TCPs in view)."""
    prefixes = [a.prefix for a in arms]
    if len(set(prefixes)) != len(prefixes):
        raise ValueError(f"arms need distinct prefixes, got {prefixes}")
    parts = objects if isinstance(objects, Fragment) else Fragment(objects)
    # A soft key light from above and behind the arms (its shadow falls away from the work area)
    # and a shadowless fill from the camera side: no hard black shadow over the objects.
    world = (
        '    <light name="key" pos="0 -1 2.5" dir="0 0.4 -1" directional="true" diffuse="0.6 0.6 0.6" '
        'castshadow="false"/>\n'
        '    <light name="fill" pos="0.6 1.2 2.0" dir="-0.3 -0.5 -1" directional="true" castshadow="false" '
        'diffuse="0.45 0.45 0.45"/>\n'
        f'    <geom name="floor" type="plane" size="8 8 0.1" rgba="0.8 0.8 0.8 1" {WORLD_CONTACT}/>\n' + table.mjcf()
    )
    arm_parts = Fragment()
    for a in arms:
        x, y, z = a.base_xyz
        mount = Pose((x, y, table.height + z), (0.0, 0.0, a.base_yaw))
        f = a.spec.mjcf_fragment(mount=mount, ee=a.end_effector)
        if a.ee and a.wrist_camera:
            tag = f'<site name="{a.ft_site}"'
            f.body = f.body.replace(tag, _wrist_camera(a) + "\n" + tag, 1)
        if a.ee:
            f.sensor += [
                f'<force name="{a.force_sensor}" site="{a.ft_site}"/>',
                f'<torque name="{a.torque_sensor}" site="{a.ft_site}"/>',
            ]
        arm_parts = arm_parts + f
    if cameras is None:
        wx, wy, wz = work_area
        dist = external_distance or (0.9 if len(arms) > 1 else 0.7)
        cameras = (external_camera((wx, wy, table.height + wz), distance=dist),)
    world += "".join(f"    {c.mjcf()}\n" for c in cameras)
    # Shadow map 1024 (MuJoCo's default 4096): with software rendering (OSMesa, CPU) a frame then
    # costs about 35 ms instead of 110 ms per camera; at policy image sizes (up to 224 px) the
    # two render the same shadows, only softer-edged.
    xml = mjcf_document(
        name,
        world,
        arm_parts + parts,
        timestep=timestep,
        head='\n  <visual><global offwidth="640" offheight="480"/>'
        '<headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3"/>'
        '<quality shadowsize="1024"/></visual>',
    )
    wrist = tuple(a.wrist_camera_name for a in arms if a.ee and a.wrist_camera)
    return Scene(xml, tuple(arms), table, wrist + tuple(c.name for c in cameras))


PLATFORMS = {
    "ur5e_pgi": (MountedArm("ur5e", "pgi_140_80"),),
    "ur5e_l20": (MountedArm("ur5e", "linker_l20"),),
    "fr3_pgi": (MountedArm("fr3", "pgi_140_80", base_xyz=(0.0, -0.35, 0.0), base_yaw=np.pi / 2),),
    "dual_ur5e_pgi": (
        MountedArm("ur5e", "pgi_140_80", "left_", (-0.3, -0.35, 0.0)),
        MountedArm("ur5e", "pgi_140_80", "right_", (0.4, -0.35, 0.0)),
    ),
}


def platform(name: str, objects: str | Fragment = "", **kwargs) -> Scene:  # kwargs: build_scene's
    """The paper's platforms by name: ur5e_pgi, ur5e_l20, fr3_pgi, dual_ur5e_pgi."""
    if name not in PLATFORMS:
        raise KeyError(f"unknown platform {name!r}; known: {sorted(PLATFORMS)}")
    return build_scene(PLATFORMS[name], objects=objects, name=name, **kwargs)


def is_end_effector_body(arm: MountedArm, body_name: str) -> bool:
    """Whether a body of the built model belongs to ``arm``'s end effector (its mount, the PGI's
    housing and jaws, the L20's palm and fingers)."""
    return body_name.startswith((arm.prefix + "pgi_", arm.prefix + "l20_")) or body_name == arm.prefix + "ee_mount"


def end_effector_contacts_only(m, arms: Sequence[MountedArm], keep: Sequence[str] = ("pad",)) -> None:
    """In a compiled scene ``m``, turn off the contacts of the arms' links, bases, end-effector
    bodies and mounts except geoms whose name contains one of ``keep`` (e.g. the gripper pads),
    and of the table box and the floor (a task lays a collision plane on the table top instead):
    fewer contact candidates for MJX, and task objects touch the robot only where a tool would."""
    import mujoco

    robot_bodies = set()
    for a in arms:
        for b in range(m.nbody):
            nm = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
            if nm.startswith(a.prefix) and (
                nm in a.spec.link_names or nm == a.spec.base_name or is_end_effector_body(a, nm)
            ):
                robot_bodies.add(b)
    for g in range(m.ngeom):
        nm = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if nm in ("floor", "table"):
            m.geom_contype[g] = m.geom_conaffinity[g] = 0
        elif m.geom_bodyid[g] in robot_bodies and not any(k in nm for k in keep):
            m.geom_contype[g] = m.geom_conaffinity[g] = 0
