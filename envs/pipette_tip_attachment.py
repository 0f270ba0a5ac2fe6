"""Pipette tip attachment (UR5e + PGI-140-80): press a held pipette's nozzle into a tip in the tip box.

Geometry (contact-rich, +-0.25 mm; Table II). The episode starts with the
pipette in the closed jaws. Its nozzle ends in a ring of 16 spheres (radius
0.1 mm, outer radius 2.5 mm), 70 mm below the TCP. The tip box holds 15 tips
in a 3 x 5 grid at the standard 9 mm pitch; the target tip is marked blue.
Its bore is a ring of 16 boxes, 8 mm deep, whose faces are tangent to a
circle 0.2 mm outside the nozzle, with a flat rim and no lead-in, over a
floor (the narrowing of a real tip's cone, where the nozzle seals). The
nozzle's spheres are small (0.1 mm) so that its edge is almost square: a
nozzle within 0.2 mm of the tip axis enters without touching (the radial
play inside is 0.2-0.3 mm); one 0.5 mm off (twice the tolerance) stands
with a row of spheres on the flat rim. The expert enters the last 1.5 mm
over the rim at 0.5 mm a control step: at 1.5 mm a step a nozzle twice the
tolerance off met the rim fast enough to bounce sideways, and 7 of 50 such
attempts slid in on the way back down; at 0.5 mm a step none of 50 did
(``jax.random.key(123)``, this project's 2-core CPU).

Attachment (a rule: MuJoCo does not model the press fit of the nozzle's
cone in the tip's). A tip is attached when the nozzle sits on the bore's
floor (at least 7 mm below the rim, within 1 mm of the axis) and the wrist
force sensor reads at least 8 N at the end of a control period: a real tip
needs a firm axial push to seal.

Failure modes (Section IV-A: "enough, but not too much, axial force"):
- too much force: the wrist reads more than 25 N while the nozzle is within
  5 mm of the tip: the tip is crushed (or wedged so that it cannot be
  ejected); the episode fails. The expert presses with about 10 N; pressing
  in steps of 1 cm (about 30 N against the floor) crushes it.
- rim strike (jam): the nozzle pressed onto the rim, outside the bore (force
  over 3 N with the nozzle less than 1 mm into the bore), for 6 control
  steps in all: jammed, the episode fails. A real nozzle there chips or
  deforms the tip's mouth. The rule models that damage; the geometry, not
  the rule, keeps a misaligned nozzle out: without it (and entering at the
  old 1.5 mm a step) the same 7 of 50 twice-tolerance attempts got in and
  the other 43 stood on the rim until the time limit.

Simplified (stated plainly):
- the hold is a weld of the pipette to the gripper housing, standing in for
  the jaws' grasp of the handle (a 70 mm lever below a two-pad pinch swings
  in MuJoCo's soft contacts; a real pipette in a PGI does not); the jaws are
  closed on the handle and do not touch it;
- the tip box stands in a fixed holder on the bench, and the target tip is
  held rigidly in it (both mocap bodies placed at reset: a real tip seated
  in its rack does not move under a 25 N push); the other 14 tips are drawn
  and collide with nothing;
- the paper varies only the target hole; here the box also stands anywhere
  in a 6 x 6 cm square, yawed up to +-10 degrees, and the arm starts within
  +-3 cm of its start pose;
- only the nozzle's bottom ring collides with the tip (not the nozzle's
  shaft); force rules are judged once per control period.

Success: tip attached, nozzle at least 7 mm into the bore with its axis
within 0.25 mm of the tip's, not crushed or jammed. Sparse reward.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from robots import get_end_effector
from robots._xml import Fragment
from robots.sim import Names

from .arm_env import ArmEnv
from .experts import insert, ramp
from .geometry import BIT_A, box_ring, quat_mul, yaw_quat

TOLERANCE = 0.00025
# pipette, in its own frame: origin at the nozzle's bottom centre, z up the pipette
R_NOZ, RHO, N_NOZ = 0.0025, 0.0001, 16
NOZ_Z = 0.070  # TCP (handle centre) above the nozzle bottom
R_HANDLE, HANDLE_HALF = 0.007, 0.025
# tip, in its own frame: origin at the collar's bottom (on the box plate), z up
N_BORE, CLEARANCE, WALL_T = 16, 0.0002, 0.0006
FLOOR_Z, RIM_Z = 0.002, 0.010  # bore floor and rim above the collar bottom
BORE_DEPTH = RIM_Z - FLOOR_Z
DEPTH_OK = 0.007  # nozzle bottom below the rim: on the floor (8 mm) less a margin
# tip box, in its own frame: origin at the box's bottom centre
PITCH, ROWS, COLS = 0.009, 3, 5
BOX_HALF = (0.030, 0.020, 0.024)
PLATE_Z = 0.050  # top of the plate above the box bottom
F_ATTACH, F_CRUSH, F_RIM = 8.0, 25.0, 3.0
JAM_STEPS = 6
REGION_CENTER = (0.0, 0.14)
YAW_MAX = float(np.deg2rad(10.0))
CONTACT = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'
BLUE = 'rgba="0.2 0.45 0.9 0.9"'


def holes() -> np.ndarray:
    """The 15 hole centres (x, y) in the box frame, row-major."""
    xs = (np.arange(COLS) - (COLS - 1) / 2) * PITCH
    ys = (np.arange(ROWS) - (ROWS - 1) / 2) * PITCH
    return np.array([(x, y) for y in ys for x in xs])


def pipette_xml() -> str:
    g = []
    for i in range(N_NOZ):
        a = 2 * np.pi * i / N_NOZ
        r = R_NOZ - RHO
        g.append(
            f'<geom type="sphere" size="{RHO}" pos="{r * np.cos(a):.6f} {r * np.sin(a):.6f} {RHO}" '
            f'contype="{BIT_A}" conaffinity="0" {CONTACT} rgba="0.85 0.85 0.8 1"/>'
        )
    g.append(
        f'<geom type="cylinder" size="{R_NOZ} 0.0125" pos="0 0 0.0125" contype="0" conaffinity="0" '
        f'rgba="0.85 0.85 0.8 1"/>'
    )
    g.append(
        '<geom type="cylinder" size="0.005 0.008" pos="0 0 0.033" contype="0" conaffinity="0" rgba="0.3 0.5 0.8 1"/>'
    )
    g.append(
        f'<geom type="box" size="{R_HANDLE} {R_HANDLE} {HANDLE_HALF}" pos="0 0 {NOZ_Z}" contype="0" '
        f'conaffinity="0" rgba="0.3 0.5 0.8 1"/>'
    )
    g.append(
        f'<geom type="cylinder" size="0.004 0.01" pos="0 0 {NOZ_Z + HANDLE_HALF + 0.015}" contype="0" '
        f'conaffinity="0" rgba="0.9 0.9 0.9 1"/>'
    )
    return (
        '<body name="pipette" pos="0 0.2 1.0"><freejoint name="pipette"/>'
        f'<inertial pos="0 0 {NOZ_Z}" mass="0.03" diaginertia="2e-5 2e-5 2e-6"/>'
        '<site name="nozzle" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def tip_xml() -> str:
    rin = R_NOZ + CLEARANCE
    g = box_ring(N_BORE, rin, WALL_T, FLOOR_Z, BORE_DEPTH, f'contype="0" conaffinity="{BIT_A}" {CONTACT} {BLUE}')
    g.append(
        f'<geom type="box" size="{rin:.5f} {rin:.5f} 0.001" pos="0 0 {FLOOR_Z - 0.001}" contype="0" '
        f'conaffinity="{BIT_A}" {CONTACT} {BLUE}/>'
    )
    g.append(f'<geom type="cylinder" size="0.0042 0.001" pos="0 0 0.001" contype="0" conaffinity="0" {BLUE}/>')
    g.append(f'<geom type="cylinder" size="0.0015 0.02" pos="0 0 -0.02" contype="0" conaffinity="0" {BLUE}/>')
    return (
        '<body name="tip" mocap="true" pos="0 0.2 0.9">'
        f'<site name="tip_rim" pos="0 0 {RIM_Z}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def tip_box_xml() -> str:
    bx, by, bz = BOX_HALF
    g = [
        f'<geom type="box" size="{bx} {by} {bz}" pos="0 0 {bz}" contype="0" conaffinity="0" rgba="0.35 0.35 0.4 0.9"/>',
        f'<geom type="box" size="{bx + 0.002} {by + 0.002} 0.001" pos="0 0 {PLATE_Z - 0.001}" contype="0" '
        f'conaffinity="0" rgba="0.5 0.5 0.55 1"/>',
    ]
    for x, y in holes():  # the other tips: drawn only (the target's twin hides inside it)
        g.append(
            f'<geom type="cylinder" size="0.0040 0.0045" pos="{x:.4f} {y:.4f} {PLATE_Z + 0.0045}" contype="0" '
            f'conaffinity="0" rgba="0.92 0.92 0.9 0.8"/>'
        )
    return '<body name="tip_box" mocap="true" pos="0 0 0.75">' + "".join(g) + "</body>\n"


class PipetteTipAttachment(ArmEnv):
    name = "pipette_tip_attachment"
    view_object, view_target = ("pipette",), ("tip", "tip_box")  # what its cameras must show (envs/cameras.py)
    platform = "ur5e_pgi"
    instruction = "attach a pipette tip from the tip box to the pipette"
    keep_robot_geoms = ()  # the welded pipette's nozzle is the only tool contact

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = TOLERANCE
        max_decisions: int = 90
        variation_m: tuple = (0.06, 0.06)

    def _pipette_in_housing(self):
        """Pipette pose (nozzle position, quaternion) in the gripper housing (= flange) frame."""
        tcp = np.asarray(get_end_effector("pgi_140_80").tcp.xyz)
        return tcp + np.array([0.0, 0.0, NOZ_Z]), np.array([0.0, 1.0, 0.0, 0.0])  # pipette z up = tool -z

    def objects(self):
        pos, quat = self._pipette_in_housing()
        weld = (
            f'<weld name="hold" body1="pgi_housing" body2="pipette" relpose="{pos[0]:.6f} {pos[1]:.6f} '
            f'{pos[2]:.6f} {quat[0]} {quat[1]} {quat[2]} {quat[3]}" solref="0.004 1" '
            'solimp="0.99 0.999 0.0005"/>'
        )
        return Fragment(self.table_plane() + tip_box_xml() + tip_xml() + pipette_xml(), equality=[weld])

    def _ids(self, m):
        n = Names(m)
        self.pipette_q, self.pipette_b = n.qpos("pipette"), n.body("pipette")
        self.housing_b = n.body("pgi_housing")
        self.tip_mocap, self.box_mocap = n.mocap("tip"), n.mocap("tip_box")
        self.tip_b = n.body("tip")
        self.nozzle_site, self.rim_site = n.site("nozzle"), n.site("tip_rim")
        s = self.slots[0]
        self.jaw_q = np.array([n.qpos(f"{s.arm.prefix}pgi_left"), n.qpos(f"{s.arm.prefix}pgi_right")])
        self.table_z = self.scene_table_height()

    def start_tcp_offset(self):
        return np.array([[0.0, 0.0, -0.12]])  # nozzle about 13 cm above the table, 13 cm beside the box

    def initial_ee_command(self, s):
        return jnp.ones(1)  # the jaws start closed on the handle

    def reset_task(self, rng, qpos, info):
        kb, ky, kh = jax.random.split(rng, 3)
        c = jnp.asarray(REGION_CENTER)
        half = jnp.asarray(self.variation_m) / 2
        pb = c + jax.random.uniform(kb, (2,), minval=-half, maxval=half)
        yaw = jax.random.uniform(ky, (), minval=-YAW_MAX, maxval=YAW_MAX)
        hole = jax.random.randint(kh, (), 0, ROWS * COLS)
        cs, sn = jnp.cos(yaw), jnp.sin(yaw)
        pt = pb + jnp.array([[cs, -sn], [sn, cs]]) @ jnp.asarray(holes())[hole]
        z = self.table_z
        info["box_pose"] = jnp.concatenate([jnp.array([pb[0], pb[1], z]), yaw_quat(yaw)])
        info["tip_pose"] = jnp.concatenate([jnp.array([pt[0], pt[1], z + PLATE_Z]), yaw_quat(yaw)])
        info["hole"] = hole
        # jaws closed on the handle; the pipette where the weld holds it
        qpos = qpos.at[self.jaw_q].set(R_HANDLE)
        dk = mjx.kinematics(self.mx, self._data0.replace(qpos=qpos))
        pos, quat = self._pipette_in_housing()
        Rh = dk.xmat[self.housing_b]
        p = dk.xpos[self.housing_b] + Rh @ jnp.asarray(pos)
        qpos = qpos.at[self.pipette_q : self.pipette_q + 7].set(
            jnp.concatenate([p, quat_mul(dk.xquat[self.housing_b], jnp.asarray(quat))])
        )
        info.update(
            attached=jnp.zeros((), bool),
            crushed=jnp.zeros((), bool),
            jammed=jnp.zeros((), bool),
            rim_steps=jnp.zeros((), jnp.int32),
            peak_force=jnp.zeros(()),
            phase=jnp.zeros((), jnp.int32),
        )
        return qpos, info

    def place_mocap(self, d, info):
        pos = d.mocap_pos.at[self.box_mocap].set(info["box_pose"][:3]).at[self.tip_mocap].set(info["tip_pose"][:3])
        quat = d.mocap_quat.at[self.box_mocap].set(info["box_pose"][3:]).at[self.tip_mocap].set(info["tip_pose"][3:])
        return d.replace(mocap_pos=pos, mocap_quat=quat)

    # -- geometry ---------------------------------------------------------------
    def geometry(self, d):
        s = self.slots[0]
        tcp, Rt = self.tcp_world(d, s)
        nozzle = d.site_xpos[self.nozzle_site]
        rim = d.site_xpos[self.rim_site]
        off = d.xmat[self.tip_b].T @ (nozzle - rim)  # nozzle bottom in the tip frame, from the rim centre
        return dict(tcp=tcp, R=Rt, nozzle=nozzle, rim=rim, lateral=jnp.linalg.norm(off[:2]), depth=-off[2])

    def force(self, d):
        """The wrist force sensor's reading, N (its magnitude)."""
        return jnp.linalg.norm(self.wrench(d, self.slots[0])[0])

    def task_update(self, d, info):
        g = self.geometry(d)
        f = self.force(d)
        info = dict(info)
        near = (g["lateral"] < 0.005) & (g["depth"] > -0.005)
        seated = (g["depth"] >= DEPTH_OK) & (g["lateral"] < 0.001)
        info["attached"] = info["attached"] | (seated & (f >= F_ATTACH))
        info["crushed"] = info["crushed"] | (near & (f > F_CRUSH))
        on_rim = near & (g["depth"] < 0.001) & (f > F_RIM)
        info["rim_steps"] = info["rim_steps"] + on_rim.astype(jnp.int32)
        info["jammed"] = info["jammed"] | (info["rim_steps"] >= JAM_STEPS)
        info["peak_force"] = jnp.maximum(info["peak_force"], jnp.where(near, f, 0.0))
        aligned = (g["lateral"] < 0.003) & (g["depth"] > -0.01)
        info["phase"] = jnp.where(info["attached"], 3, jnp.where(aligned, jnp.where(g["depth"] > 0, 2, 1), 0))
        return info

    def privileged(self, d, info):
        return jnp.concatenate(
            [
                d.qpos[self.pipette_q : self.pipette_q + 7],
                info["tip_pose"],
                info["box_pose"],
                self.force(d)[None] / F_ATTACH,
                jnp.stack([info["phase"], info["rim_steps"]]).astype(jnp.float32),
            ]
        )

    def offsets(self, d, info):
        """TCP to the rim, nozzle to the rim, nozzle to the bore floor."""
        g = self.geometry(d)
        floor = g["rim"] - jnp.array([0.0, 0.0, BORE_DEPTH])
        return [g["rim"] - g["tcp"], g["rim"] - g["nozzle"], floor - g["nozzle"]]

    def success(self, d, info):
        g = self.geometry(d)
        return (
            info["attached"]
            & (g["depth"] >= DEPTH_OK)
            & (g["lateral"] <= self.tolerance_m)
            & ~info["crushed"]
            & ~info["jammed"]
        )

    def failed(self, d, info):
        return info["crushed"] | info["jammed"]

    def task_metrics(self, d, info):
        g = self.geometry(d)
        return {
            "depth": g["depth"],
            "lateral": g["lateral"],
            "phase": info["phase"],
            "attached": info["attached"],
            "crushed": info["crushed"],
            "jammed": info["jammed"],
            "rim_steps": info["rim_steps"],
            "peak_force": info["peak_force"],
        }

    def operator_view(self, d, info):
        """Critical: the nozzle within 2 cm of the tip axis and not yet 2 mm into the bore.
        Progress: towards the bore floor."""
        g = self.geometry(d)
        err = g["rim"] - g["nozzle"]
        floor = g["rim"] - jnp.array([0.0, 0.0, BORE_DEPTH])
        critical = (jnp.linalg.norm(err[:2]) < 0.02) & (g["depth"] < 0.002)
        return {"critical": critical, "error": err, "progress": -jnp.linalg.norm(floor - g["nozzle"])}


# -- scripted expert ------------------------------------------------------------
DEFAULT_PARAMS = {"press_step_m": 0.0035, "entry_step_m": 0.0005}
LIFT = 0.015  # nozzle height over the rim while moving over the box


def expert(env: PipetteTipAttachment, params, state, rng, horizon: int = 10):
    """Carry the nozzle over the target tip plus the injected lateral error, descend, insert, press.

    The stopper expert's law for a held part (rubber_stopper_insertion.insert), with a goal two
    press steps below the bore's floor: inside the bore the nozzle descends 1.5 mm a step and,
    within 0.5 mm of the floor, presses with steps of ``press_step_m`` (the arm's force mode turns
    a blocked step into about 3 N per mm).
    """
    d = state.data
    s = env.slots[0]
    g = env.geometry(d)
    tcp, nozzle = g["tcp"], g["nozzle"]
    goal, v, inside = insert(
        state,
        nozzle,
        g["rim"],
        g["depth"],
        g["lateral"],
        params["lateral_error_m"],
        sink=BORE_DEPTH + 2.0 * params["press_step_m"],
        lift=LIFT,
    )
    at_floor = inside * ramp(g["depth"], BORE_DEPTH - 0.0015, BORE_DEPTH - 0.0005)
    v = v + at_floor * (params["press_step_m"] - v)
    # the last 1.5 mm over the rim at ``entry_step_m`` a step, as an operator enters a tip: a nozzle
    # that meets the rim at 1.5 mm a step bounces off it, sideways, and 3 of 50 at twice the
    # tolerance slid in on the way back down (measured: 7 of 50 with the rim rule below at 6 steps)
    entering = (1.0 - inside) * (1.0 - ramp(-g["depth"], 0.0015, 0.0025))
    v = v + entering * (jnp.minimum(v, params["entry_step_m"]) - v)
    arm = env.arm_deltas(d, s, tcp, g["R"], tcp + (goal - nozzle), v, horizon)
    return jnp.concatenate([arm, jnp.ones((horizon, 1))], -1)


ENV = PipetteTipAttachment
