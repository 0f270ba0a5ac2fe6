"""Rubber stopper insertion (UR5e + PGI-140-80): pick a stopper off the table, insert it into a bottle.

Geometry (contact-light, +-0.5 mm; Table II). The stopper is one body: a
plug whose bottom edge is a ring of 12 spheres (radius 0.25 mm, outer radius
4 mm) and a capsule head (radius 9 mm) that the jaws grasp. The bottle neck
is a ring of 16 boxes whose faces are tangent to a circle 0.3 mm outside the
plug, with a flat rim and no lead-in; a floor inside the neck 10 mm below
the rim stops the plug. Allowing for both polygons the radial clearance is
0.3-0.5 mm depending on direction, so a plug within 0.3 mm of the axis drops
in, one 0.6 mm or more off lands on the rim and jams.

Failure modes of the paper (Section IV-A):
- grasp height. A low grasp (jaw tips near the plug) lets the jaws hit the
  bottle shoulder before the plug is 8 mm deep: insufficient insertion,
  physically. A high grasp squeezes the stopper's upper lip: modelled as a
  rule, the stopper counts as crushed (episode failed) when the jaws close
  with the TCP more than 46 mm above the plug bottom.
- bottle motion. The bottle (250 g) is free on the table; pushing on its rim
  or shoulder moves or tips it; a tipped bottle ends the episode.

Success: plug bottom at least 8 mm below the rim, lateral offset of the plug
axis from the neck axis within 0.5 mm, stopper not crushed. Sparse reward.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from robots.sim import Names

from .arm_env import ArmEnv
from .experts import ROT_SHARE, insert, pick
from .geometry import BIT_A, BIT_B, BIT_PAD, box_ring, yaw_quat

R_PLUG = 0.004
RHO = 0.00025
N_PLUG = 12
N_NECK = 16
CLEARANCE = 0.0003  # face clearance of the neck polygon
HEAD_R, HEAD_Z, HEAD_HALF = 0.009, 0.021, 0.005
GRASP_Z = 0.038  # nominal TCP height above the plug bottom
CRUSH_Z = 0.046
GRASP_TOLERANCE = 0.003  # the operator's lateral tolerance while the jaws approach the head
BODY_HALF = (0.02, 0.02, 0.03)
RIM_Z = 0.065  # rim height above the bottle base
NECK_DEPTH = 0.016
FLOOR_DEPTH = 0.010
DEPTH_OK = 0.008
CONTACT = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'
REGION_CENTER = (0.0, 0.12)


def stopper_xml() -> str:
    g = []
    for i in range(N_PLUG):
        a = 2 * np.pi * i / N_PLUG
        r = R_PLUG - RHO
        g.append(
            f'<geom type="sphere" size="{RHO}" pos="{r * np.cos(a):.6f} {r * np.sin(a):.6f} {RHO}" '
            f'contype="{BIT_A}" conaffinity="0" {CONTACT} rgba="0.8 0.3 0.2 1"/>'
        )
    g.append(
        f'<geom type="cylinder" size="{R_PLUG} 0.005" pos="0 0 0.005" contype="0" conaffinity="0" '
        f'rgba="0.8 0.3 0.2 1"/>'
    )
    g.append(
        f'<geom name="stopper_head" type="capsule" size="{HEAD_R} {HEAD_HALF}" pos="0 0 {HEAD_Z}" '
        f'contype="{BIT_PAD}" conaffinity="0" friction="1.2 0.01 0.0001" {CONTACT} rgba="0.8 0.3 0.2 1"/>'
    )
    return (
        '<body name="stopper" pos="0 0.2 0.8"><freejoint name="stopper"/>'
        '<inertial pos="0 0 0.018" mass="0.012" diaginertia="2e-6 2e-6 6e-7"/>'
        '<site name="plug_bottom" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def bottle_xml() -> str:
    bx, by, bz = BODY_HALF
    g = [
        f'<geom name="bottle_body" type="box" size="{bx} {by} {bz}" pos="0 0 {bz}" contype="{BIT_PAD | BIT_B}" '
        f'conaffinity="0" {CONTACT} rgba="0.6 0.4 0.2 0.6"/>'
    ]
    g += box_ring(
        N_NECK,
        R_PLUG + CLEARANCE,
        0.002,
        RIM_Z - NECK_DEPTH,
        NECK_DEPTH,
        f'contype="0" conaffinity="{BIT_A}" {CONTACT} rgba="0.6 0.4 0.2 0.8"',
    )
    g.append(
        f'<geom type="box" size="0.006 0.006 0.003" pos="0 0 {RIM_Z - FLOOR_DEPTH - 0.003}" contype="0" '
        f'conaffinity="{BIT_A}" {CONTACT} rgba="0.3 0.3 0.3 1"/>'
    )
    I = 0.25 * (bx**2 + bz**2) / 3 * 4
    return (
        f'<body name="bottle" pos="0 0 0.75"><freejoint name="bottle"/>'
        f'<inertial pos="0 0 {bz}" mass="0.25" diaginertia="{I:.3e} {I:.3e} {0.25 * 8 * bx * bx / 6:.3e}"/>'
        f'<site name="rim" pos="0 0 {RIM_Z}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


class RubberStopperInsertion(ArmEnv):
    name = "rubber_stopper_insertion"
    view_object, view_target = ("stopper",), ("bottle",)  # what its cameras must show (envs/cameras.py)
    platform = "ur5e_pgi"
    instruction = "insert the rubber stopper into the reagent bottle"

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = 0.0005
        max_decisions: int = 140
        grip_force: float = 40.0  # N per jaw (PGI-140-80 minimum setting: a rubber part)

    def objects(self):
        return self.table_plane() + stopper_xml() + bottle_xml()

    def _ids(self, m):
        n = Names(m)
        self.stopper_q, self.bottle_q = n.qpos("stopper"), n.qpos("bottle")
        self.stopper_b, self.bottle_b = n.body("stopper"), n.body("bottle")
        self.plug_site, self.rim_site = n.site("plug_bottom"), n.site("rim")
        for s in self.slots:
            m.actuator_forcerange[s.ee_act] = (-self.grip_force, self.grip_force)
        self.table_z = self.scene_table_height()

    def reset_task(self, rng, qpos, info):
        kb, ks, ky1, ky2 = jax.random.split(rng, 4)
        c = jnp.asarray(REGION_CENTER)
        half = jnp.asarray(self.variation_m) / 2
        pb = c + jax.random.uniform(kb, (2,), minval=-half, maxval=half)
        cand = c + jax.random.uniform(ks, (8, 2), minval=-half, maxval=half)
        ok = jnp.linalg.norm(cand - pb, axis=-1) > 0.1
        ps = cand[jnp.argmax(ok)]
        z = self.table_z
        qpos = qpos.at[self.bottle_q : self.bottle_q + 7].set(
            jnp.concatenate([jnp.array([pb[0], pb[1], z]), yaw_quat(jax.random.uniform(ky1, (), maxval=2 * jnp.pi))])
        )
        qpos = qpos.at[self.stopper_q : self.stopper_q + 7].set(
            jnp.concatenate([jnp.array([ps[0], ps[1], z]), yaw_quat(jax.random.uniform(ky2, (), maxval=2 * jnp.pi))])
        )
        info["crushed"] = jnp.zeros((), bool)
        info["phase"] = jnp.zeros((), jnp.int32)
        return qpos, info

    # -- geometry ---------------------------------------------------------------
    def geometry(self, d):
        s = self.slots[0]
        tcp, Rt = self.tcp_world(d, s)
        plug = d.site_xpos[self.plug_site]
        Rs = d.xmat[self.stopper_b]
        rim = d.site_xpos[self.rim_site]
        Rb = d.xmat[self.bottle_b]
        rel = Rs.T @ (tcp - plug)  # TCP in the stopper frame
        off = Rb.T @ (plug - rim)  # plug bottom in the bottle frame, from the rim centre
        return dict(
            tcp=tcp,
            R=Rt,
            plug=plug,
            Rs=Rs,
            rim=rim,
            Rb=Rb,
            grasp_rel=rel,
            lateral=jnp.linalg.norm(off[:2]),
            depth=-off[2],
            closure=self.ee_state(d, s)[0],
        )

    def _grasped(self, g):
        return (
            (g["closure"] > 0.7)
            & (jnp.linalg.norm(g["grasp_rel"][:2]) < 0.004)
            & (g["grasp_rel"][2] > 0.015)
            & (g["grasp_rel"][2] < 0.06)
        )

    def task_update(self, d, info):
        g = self.geometry(d)
        grasped = self._grasped(g)
        info = dict(info)
        info["crushed"] = info["crushed"] | (grasped & (g["grasp_rel"][2] > CRUSH_Z))
        aligned = grasped & (jnp.linalg.norm((g["plug"] - g["rim"])[:2]) < 0.003) & (g["depth"] > -0.01)
        info["phase"] = jnp.where(grasped, jnp.where(aligned, jnp.where(g["depth"] > 0, 3, 2), 1), 0)
        return info

    def privileged(self, d, info):
        g = self.geometry(d)
        sq = d.qpos[self.stopper_q : self.stopper_q + 7]
        bq = d.qpos[self.bottle_q : self.bottle_q + 7]
        return jnp.concatenate([sq, bq, g["grasp_rel"][2:3], info["phase"][None].astype(jnp.float32)])

    def offsets(self, d, info):
        """TCP to the nominal grasp point, TCP to the rim, plug bottom to the rim."""
        g = self.geometry(d)
        grasp_pt = g["plug"] + g["Rs"] @ jnp.array([0.0, 0.0, GRASP_Z])
        return [grasp_pt - g["tcp"], g["rim"] - g["tcp"], g["rim"] - g["plug"]]

    def success(self, d, info):
        g = self.geometry(d)
        return (g["depth"] >= DEPTH_OK) & (g["lateral"] <= self.tolerance_m) & ~info["crushed"]

    def failed(self, d, info):
        upright = d.xmat[self.bottle_b][2, 2] > 0.9
        on_table = d.site_xpos[self.plug_site][2] > self.table_z - 0.02
        return info["crushed"] | ~upright | ~on_table

    def task_metrics(self, d, info):
        g = self.geometry(d)
        return {
            "depth": g["depth"],
            "lateral": g["lateral"],
            "phase": info["phase"],
            "grasp_height": g["grasp_rel"][2],
            "crushed": info["crushed"],
        }

    def operator_view(self, d, info):
        """Two critical phases: approaching the grasp (TCP within 3 cm of the grasp point, jaws not
        yet closed on the stopper: the grasp height decides crushing and shoulder strikes, so the
        operator watches the descent and when the jaws close, to a 3 mm grasp tolerance: the jaws
        centre on a 9 mm head), and the insertion (stopper in hand within 2 cm of the neck axis and
        not yet 2 mm into the neck, to the task's tolerance). Progress: towards the grasp, then
        towards the seat; phase: 0 free, 1 grasped."""
        g = self.geometry(d)
        grasped = info["phase"] >= 1
        grasp_pt = g["plug"] + g["Rs"] @ jnp.array([0.0, 0.0, GRASP_Z])
        to_grasp = grasp_pt - g["tcp"]
        err = jnp.where(grasped, g["rim"] - g["plug"], to_grasp)
        seat = g["rim"] - jnp.array([0.0, 0.0, FLOOR_DEPTH])
        progress = jnp.where(grasped, 1.0 - jnp.linalg.norm(seat - g["plug"]), -jnp.linalg.norm(to_grasp))
        inserting = grasped & (jnp.linalg.norm(err[:2]) < 0.02) & (g["depth"] < 0.002)
        approaching = ~grasped & (jnp.linalg.norm(to_grasp) < 0.03)
        tolerance = jnp.where(grasped, self.tolerance_m, GRASP_TOLERANCE)
        return {
            "critical": inserting | approaching,
            "error": err,
            "progress": progress,
            "phase": info["phase"].astype(jnp.float32),
            "tolerance": tolerance,
        }


# -- scripted expert ------------------------------------------------------------
DEFAULT_PARAMS = {"grasp_z": GRASP_Z}


def expert(env: RubberStopperInsertion, params, state, rng, horizon: int = 10):
    """Grasp at ``grasp_z`` (TCP above the plug bottom), carry, align the plug over the neck plus the
    injected lateral error, insert down to the neck's floor.

    A feedback law of what the policy observes (the TCP-to-grasp-point and plug-to-rim offsets and
    the grasp phase), without thresholds: goals, speeds and the gripper blend smoothly (``ramp``)
    with the lateral error, so that nearby states get nearby chunks: ``pick`` while free,
    ``insert`` once held (the neck's clearance is 0.3 mm).
    """
    d = state.data
    s = env.slots[0]
    g = env.geometry(d)
    tcp, plug = g["tcp"], g["plug"]
    grasped = state.info["phase"] >= 1
    goal_free, grip_free, v_free = pick(env, state, tcp, plug, g["Rs"], params["grasp_z"])
    plug_goal, v_held, _ = insert(
        state, plug, g["rim"], g["depth"], g["lateral"], params["lateral_error_m"], sink=FLOOR_DEPTH + 0.002
    )
    goal = jnp.where(grasped, tcp + (plug_goal - plug), goal_free)
    vmax = jnp.where(grasped, v_held, v_free)
    grip = jnp.where(grasped, 1.0, grip_free)
    arm = env.arm_deltas(
        d,
        s,
        tcp,
        g["R"],
        goal,
        vmax,
        horizon,  # keeping the tool's home orientation
        rot_share=ROT_SHARE,
    )
    return jnp.concatenate([arm, jnp.full((horizon, 1), grip)], -1)


ENV = RubberStopperInsertion
