"""Alcohol lamp extinguishing (UR5e + PGI-140-80): pick up the extinguisher cap, seat it over the lamp.

Geometry (contact-light, +-1 mm; Table II). The cap (25 g, free on the table,
mouth down) is one body: a skirt of 16 boxes, 12 mm tall, whose inner faces
are tangent to a circle 1 mm outside the lamp's collar; a flat inner roof
10 mm above the skirt's bottom edge, which seats on the collar; three small
feet it stands on; a capsule knob on top that the jaws grasp. The lamp
(300 g glass, free on the table, 80 mm across at its base) carries a collar
of radius 8 mm at 75 mm: its top edge is a ring of 12 spheres (radius
0.5 mm: an almost square edge), with a ring of 8 lower down that keeps a
seated cap coaxial. A cap within 1 mm of the lamp's axis goes over the
collar without touching; one 2 mm off (twice the tolerance) lands with its
skirt edge on the collar's top edge.

Failure modes (Section IV-A: the cap must seat over the collar; the lamp
must not tip):
- rim strike: the skirt pressed onto the collar's edge (the cap in hand, its
  mouth within 3 mm of the collar's top, the wrist reading over 3 N) for 6
  control steps in all: the cap is jammed on the collar (a real glass cap
  rocks there and cracks or knocks the lamp); the episode fails. The rule
  models that damage; the geometry keeps a misaligned cap off: without the
  rule (JAM_STEPS = 10^6; 32 expert attempts at twice the tolerance, resets
  from key 0, 2026-12-21) 0 of 32 got on, all 32 stood on the collar's edge
  until the time limit (36 control steps pressed on it on average);
- the lamp tipped (more than 25 degrees) or pushed off the table, the cap
  dropped off the table: the episode fails.

Simplified (stated plainly): the wick and flame are drawn and do not change
(extinguishing is judged from the seated cap, as the flame goes out once
its air is cut off); only the skirt, roof and feet of the cap and the two
collar rings of the lamp collide with each other, the knob with the jaws,
the lamp's base with the jaws and the table; the cap's dome is drawn only.

Success: the cap seated (its mouth at least 9 mm below the collar's top),
its axis within 1 mm of the lamp's and within 10 degrees of vertical, the
lamp upright, nothing jammed. Sparse reward.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from robots.sim import Names

from .arm_env import ArmEnv
from .experts import insert, pick
from .geometry import BIT_A, BIT_C, BIT_PAD, box_ring, yaw_quat

TOLERANCE = 0.001
# lamp, in its own frame: origin at the base's centre on the table, z up
BASE_HALF = (0.040, 0.040, 0.025)
COLLAR_R, COLLAR_Z, RHO = 0.008, 0.075, 0.0005
N_TOP, N_LOW, LOW_DZ = 12, 8, 0.008
# cap, in its own frame: origin at the skirt's bottom (mouth) centre, z up
N_SKIRT, CLEARANCE, WALL_T = 16, 0.001, 0.0015
SKIRT_H, ROOF_Z = 0.012, 0.010
KNOB_R, KNOB_HALF, KNOB_Z = 0.006, 0.004, 0.028
GRASP_Z = 0.045  # nominal TCP height above the cap's mouth
DEPTH_OK = 0.009  # mouth below the collar's top: seated (10 mm) less a margin
F_RIM, JAM_STEPS = 3.0, 6
UPRIGHT_LAMP = float(np.cos(np.deg2rad(25.0)))
UPRIGHT_CAP = float(np.cos(np.deg2rad(10.0)))
REGION_CENTER = (0.0, 0.12)
CONTACT = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'


def lamp_xml() -> str:
    bx, by, bz = BASE_HALF
    glass = 'rgba="0.75 0.85 0.95 0.55"'
    g = [
        f'<geom name="lamp_base" type="box" size="{bx} {by} {bz}" pos="0 0 {bz}" contype="{BIT_PAD | BIT_C}" '
        f'conaffinity="0" {CONTACT} rgba="0 0 0 0"/>',
        f'<geom type="ellipsoid" size="{bx} {by} {bz + 0.008}" pos="0 0 {bz}" contype="0" conaffinity="0" {glass}/>',
        f'<geom type="cylinder" size="0.011 0.008" pos="0 0 {2 * bz + 0.008}" contype="0" conaffinity="0" {glass}/>',
        f'<geom type="cylinder" size="{COLLAR_R} 0.008" pos="0 0 {COLLAR_Z - 0.008}" contype="0" conaffinity="0" '
        f'rgba="0.7 0.6 0.3 1"/>',
        '<geom type="cylinder" size="0.002 0.004" pos="0 0 0.079" contype="0" conaffinity="0" rgba="0.95 0.95 0.9 1"/>',
        '<geom type="ellipsoid" size="0.004 0.004 0.010" pos="0 0 0.092" contype="0" conaffinity="0" '
        'rgba="1 0.55 0.1 0.6"/>',
    ]
    for n, z in ((N_TOP, COLLAR_Z - RHO), (N_LOW, COLLAR_Z - LOW_DZ)):
        for i in range(n):
            a = 2 * np.pi * i / n
            r = COLLAR_R - RHO
            g.append(
                f'<geom type="sphere" size="{RHO}" pos="{r * np.cos(a):.6f} {r * np.sin(a):.6f} {z:.6f}" '
                f'contype="{BIT_A}" conaffinity="0" {CONTACT} rgba="0.7 0.6 0.3 1"/>'
            )
    m = 0.3
    return (
        '<body name="lamp" pos="0 0 0.75"><freejoint name="lamp"/>'
        f'<inertial pos="0 0 0.022" mass="{m}" diaginertia="3e-4 3e-4 3e-4"/>'
        f'<site name="collar_top" pos="0 0 {COLLAR_Z}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def cap_xml() -> str:
    rin = COLLAR_R + CLEARANCE
    ceramic = 'rgba="0.55 0.2 0.15 1"'
    g = box_ring(
        N_SKIRT, rin, WALL_T, 0.0, SKIRT_H, f'contype="0" conaffinity="{BIT_A}" {CONTACT} {ceramic}', phase=0.5
    )
    g.append(
        f'<geom type="box" size="{rin * 0.95:.5f} {rin * 0.95:.5f} 0.001" pos="0 0 {ROOF_Z + 0.001}" '
        f'contype="0" conaffinity="{BIT_A}" {CONTACT} {ceramic}/>'
    )
    for i in range(3):  # feet: what the cap stands on, mouth down, on the table
        a = 2 * np.pi * i / 3
        r = rin + WALL_T
        g.append(
            f'<geom type="sphere" size="0.001" pos="{r * np.cos(a):.6f} {r * np.sin(a):.6f} 0.001" '
            f'contype="{BIT_C}" conaffinity="0" {CONTACT} {ceramic}/>'
        )
    g.append(
        f'<geom type="ellipsoid" size="{rin + 2 * WALL_T} {rin + 2 * WALL_T} 0.010" pos="0 0 {SKIRT_H}" '
        f'contype="0" conaffinity="0" {ceramic}/>'
    )
    g.append(
        f'<geom name="cap_knob" type="capsule" size="{KNOB_R} {KNOB_HALF}" pos="0 0 {KNOB_Z}" '
        f'contype="{BIT_PAD}" conaffinity="0" condim="4" friction="1.2 0.01 0.0001" {CONTACT} {ceramic}/>'
    )
    return (
        '<body name="cap" pos="0 0.2 0.8"><freejoint name="cap"/>'
        '<inertial pos="0 0 0.012" mass="0.025" diaginertia="3e-6 3e-6 2e-6"/>'
        '<site name="mouth" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


class AlcoholLampExtinguishing(ArmEnv):
    name = "alcohol_lamp_extinguishing"
    view_object, view_target = ("cap",), ("lamp",)  # what its cameras must show (envs/cameras.py)
    platform = "ur5e_pgi"
    instruction = "put out the alcohol lamp with its cap"

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = TOLERANCE
        max_decisions: int = 120
        grip_force: float = 40.0  # N per jaw (PGI-140-80 minimum setting: a glass cap)

    def objects(self):
        return self.table_plane() + lamp_xml() + cap_xml()

    def _ids(self, m):
        n = Names(m)
        self.lamp_q, self.cap_q = n.qpos("lamp"), n.qpos("cap")
        self.lamp_b, self.cap_b = n.body("lamp"), n.body("cap")
        self.mouth_site, self.collar_site = n.site("mouth"), n.site("collar_top")
        for s in self.slots:
            m.actuator_forcerange[s.ee_act] = (-self.grip_force, self.grip_force)
        self.table_z = self.scene_table_height()

    def reset_task(self, rng, qpos, info):
        kl, kc, ky1, ky2 = jax.random.split(rng, 4)
        c = jnp.asarray(REGION_CENTER)
        half = jnp.asarray(self.variation_m) / 2
        pl = c + jax.random.uniform(kl, (2,), minval=-half, maxval=half)
        cand = c + jax.random.uniform(kc, (8, 2), minval=-half, maxval=half)
        ok = jnp.linalg.norm(cand - pl, axis=-1) > 0.12
        pc = cand[jnp.argmax(ok)]
        z = self.table_z
        qpos = qpos.at[self.lamp_q : self.lamp_q + 7].set(
            jnp.concatenate([jnp.array([pl[0], pl[1], z]), yaw_quat(jax.random.uniform(ky1, (), maxval=2 * jnp.pi))])
        )
        qpos = qpos.at[self.cap_q : self.cap_q + 7].set(
            jnp.concatenate([jnp.array([pc[0], pc[1], z]), yaw_quat(jax.random.uniform(ky2, (), maxval=2 * jnp.pi))])
        )
        info.update(rim_steps=jnp.zeros((), jnp.int32), jammed=jnp.zeros((), bool), phase=jnp.zeros((), jnp.int32))
        return qpos, info

    # -- geometry ---------------------------------------------------------------
    def geometry(self, d):
        s = self.slots[0]
        tcp, Rt = self.tcp_world(d, s)
        mouth = d.site_xpos[self.mouth_site]
        Rc = d.xmat[self.cap_b]
        top = d.site_xpos[self.collar_site]
        Rl = d.xmat[self.lamp_b]
        rel = Rc.T @ (tcp - mouth)  # TCP in the cap frame
        off = Rl.T @ (mouth - top)  # cap mouth in the lamp frame, from the collar's top
        return dict(
            tcp=tcp,
            R=Rt,
            mouth=mouth,
            Rc=Rc,
            top=top,
            Rl=Rl,
            grasp_rel=rel,
            lateral=jnp.linalg.norm(off[:2]),
            depth=-off[2],
            closure=self.ee_state(d, s)[0],
        )

    def _grasped(self, g):
        return (
            (g["closure"] > 0.7)
            & (jnp.linalg.norm(g["grasp_rel"][:2]) < 0.004)
            & (g["grasp_rel"][2] > 0.03)
            & (g["grasp_rel"][2] < 0.06)
        )

    def task_update(self, d, info):
        g = self.geometry(d)
        grasped = self._grasped(g)
        f = jnp.linalg.norm(self.wrench(d, self.slots[0])[0])
        info = dict(info)
        on_rim = grasped & (g["lateral"] < 0.006) & (g["depth"] > -0.003) & (g["depth"] < 0.003) & (f > F_RIM)
        info["rim_steps"] = info["rim_steps"] + on_rim.astype(jnp.int32)
        info["jammed"] = info["jammed"] | (info["rim_steps"] >= JAM_STEPS)
        aligned = grasped & (jnp.linalg.norm((g["mouth"] - g["top"])[:2]) < 0.005) & (g["depth"] > -0.01)
        info["phase"] = jnp.where(grasped, jnp.where(aligned, jnp.where(g["depth"] > 0, 3, 2), 1), 0)
        return info

    def privileged(self, d, info):
        g = self.geometry(d)
        return jnp.concatenate(
            [
                d.qpos[self.cap_q : self.cap_q + 7],
                d.qpos[self.lamp_q : self.lamp_q + 7],
                g["grasp_rel"][2:3],
                jnp.stack([info["phase"], info["rim_steps"]]).astype(jnp.float32),
            ]
        )

    def offsets(self, d, info):
        """TCP to the nominal grasp point, TCP to the collar's top, cap mouth to the collar's top."""
        g = self.geometry(d)
        grasp_pt = g["mouth"] + g["Rc"] @ jnp.array([0.0, 0.0, GRASP_Z])
        return [grasp_pt - g["tcp"], g["top"] - g["tcp"], g["top"] - g["mouth"]]

    def _upright(self, d):
        return d.xmat[self.lamp_b][2, 2] > UPRIGHT_LAMP

    def success(self, d, info):
        g = self.geometry(d)
        return (
            (g["depth"] >= DEPTH_OK)
            & (g["lateral"] <= self.tolerance_m)
            & (g["Rc"][2, 2] > UPRIGHT_CAP)
            & self._upright(d)
            & ~info["jammed"]
        )

    def failed(self, d, info):
        lamp_off = d.xpos[self.lamp_b][2] < self.table_z - 0.02
        cap_off = d.site_xpos[self.mouth_site][2] < self.table_z - 0.02
        return info["jammed"] | ~self._upright(d) | lamp_off | cap_off

    def task_metrics(self, d, info):
        g = self.geometry(d)
        return {
            "depth": g["depth"],
            "lateral": g["lateral"],
            "phase": info["phase"],
            "jammed": info["jammed"],
            "rim_steps": info["rim_steps"],
            "lamp_upright": d.xmat[self.lamp_b][2, 2],
            "grasp_height": g["grasp_rel"][2],
        }

    def operator_view(self, d, info):
        """Critical: the cap in hand within 2 cm of the lamp's axis, its mouth not yet 2 mm below the
        collar's top. Progress: towards the grasp, then towards the seat."""
        g = self.geometry(d)
        grasped = info["phase"] >= 1
        err = g["top"] - g["mouth"]
        grasp_pt = g["mouth"] + g["Rc"] @ jnp.array([0.0, 0.0, GRASP_Z])
        seat = g["top"] - jnp.array([0.0, 0.0, ROOF_Z])
        progress = jnp.where(grasped, 1.0 - jnp.linalg.norm(seat - g["mouth"]), -jnp.linalg.norm(grasp_pt - g["tcp"]))
        critical = grasped & (jnp.linalg.norm(err[:2]) < 0.02) & (g["depth"] < 0.002)
        return {"critical": critical, "error": err, "progress": progress}


# -- scripted expert ------------------------------------------------------------
DEFAULT_PARAMS = {"grasp_z": GRASP_Z}


def expert(env: AlcoholLampExtinguishing, params, state, rng, horizon: int = 10):
    """Grasp the knob at ``grasp_z`` (TCP above the cap's mouth), carry, align the cap over the
    collar plus the injected lateral error, lower it until the roof sits on the collar: the stopper
    expert's ``pick`` and ``insert`` (rubber_stopper_insertion.py), with the cap's mouth as the part."""
    d = state.data
    s = env.slots[0]
    g = env.geometry(d)
    tcp, mouth = g["tcp"], g["mouth"]
    grasped = state.info["phase"] >= 1
    goal_free, grip_free, v_free = pick(env, state, tcp, mouth, g["Rc"], params["grasp_z"])
    mouth_goal, v_held, _ = insert(
        state, mouth, g["top"], g["depth"], g["lateral"], params["lateral_error_m"], sink=ROOF_Z + 0.002, lift=0.02
    )
    goal = jnp.where(grasped, tcp + (mouth_goal - mouth), goal_free)
    vmax = jnp.where(grasped, v_held, v_free)
    grip = jnp.where(grasped, 1.0, grip_free)
    arm = env.arm_deltas(d, s, tcp, g["R"], goal, vmax, horizon)
    return jnp.concatenate([arm, jnp.full((horizon, 1), grip)], -1)


ENV = AlcoholLampExtinguishing
