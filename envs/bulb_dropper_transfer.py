"""Bulb dropper transfer (UR5e + LinkerHand L20): aspirate liquid from a beaker, dispense it into a flask.

The liquid is an abstract volume in the task state (``info``), not simulated
fluid: the source beaker's volume sets its liquid level, and the dropper
holds a volume that changes only through the bulb. The bulb is physical:
its thumb-side wall is a body on a slide joint with a rubber spring
(5 mm stroke, 1 mL displacement), pressed by the hand's thumb tip, so
``compression`` (0..1) is measured, not commanded. Per control period, a
rise in compression expels liquid first (the tip points down) and a fall
draws in liquid or air:
- released with the tip submerged in the beaker: liquid drawn in;
  released with the tip in air: air drawn in (nothing);
- squeezed with the tip submerged in the beaker: back into the beaker;
  squeezed with the tip inside the flask neck: into the flask;
  squeezed anywhere else: spilled.

Geometry (contact-free, +-6 mm; Table II). The dropper (glass barrel,
radius 3.5 mm, drawn out to a tip of radius 1.5 mm, 22 mm long) hangs
from the pinch between thumb and index. The flask neck is a ring of 16
vertical capsules whose bore admits the tip 5.7 mm (facing a capsule) to
6.0 mm (between two) off the axis; a second ring outside it forms a
beaded lip, so a tip 12 mm off lands on the lip and is stopped there;
a tip 3 mm off enters without touching. Only the tip and barrel collide
with the glassware.

Failure modes of the paper (Section IV-A: "rim collisions or spillage",
"little tolerance for timing or pose errors"):
- rim collision: physical, as above; the episode runs out on the lip;
- spillage: squeezing too early (before the tip is in the neck) or during
  transport spills the load; more than 0.1 mL spilled ends the episode;
- timing: releasing the bulb after the tip has left the liquid draws air,
  so the load is short and the flask gets too little;
- dropping the dropper: opening the holding fingers (middle, ring,
  little) releases it; the episode ends.

Success: at least 0.8 mL dispensed into the flask, the tip at least 5 mm
below the rim with its lateral offset from the neck axis within 6 mm, the
dropper held. Sparse reward.

Simplified (stated plainly): the episode starts with the dropper in the
hand; the hold is a weld of the dropper to the palm, standing in for the
real hand's barrel grasp, which the simplified L20 (no abduction, fingers
curling only across the palm) cannot close around a vertical barrel; it
is released for good when the holding fingers' mean flexion drops below
25%. Only the thumb tip touches the bulb (the index is a visual anvil).
Both vessels stand in fixed holders: each rides on x/y slide joints with
dry friction (placed at reset, hard to shove), so there is no tipping;
the flask below its neck and the liquid are visual; no meniscus, drops,
drips or surface tension.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from robots._xml import Fragment
from robots.sim import Names

from .arm_env import ArmEnv
from .experts import lateral_offset
from .geometry import BIT_A
from .liquid import (
    CONTACT,
    RUBBER,
    V_STROKE,
    capsule_ring,
    compression,
    exchange,
    held_pose,
    hold_weld,
    holding,
    thumb_wall_xml,
    tool_in_palm,
    vessel_goal,
)

TOLERANCE = 0.006
# dropper, in its own frame: origin at the tip's lowest point, z up the barrel
R_TIP, TIP_TOP = 0.0015, 0.022
R_BARREL, BARREL = 0.0035, (0.025, 0.075)
Z_BULB = 0.092  # bulb centre above the tip
BULB = (0.0075, 0.0075, 0.013)  # bulb half sizes (visual ellipsoid)
V_CAP = 1.5  # mL the barrel holds
# hand commands [thumb_rot, thumb_flex, index, middle, ring, little]
HOLD = (1.0, 0.18, 0.5, 0.5, 0.5, 0.5)
SQUEEZE_FLEX = 0.45
# source beaker (inner radius, wall ring, rim and floor heights above the table)
SRC_R, SRC_N, SRC_WALL = 0.020, 24, 0.002
SRC_RIM, SRC_FLOOR = 0.060, 0.0  # the beaker's floor is the bench (table plane)
V_SRC0 = 15.0  # mL
# target flask neck
NECK_N = 16
NECK_RC, NECK_WALL = 0.0097, 0.0025  # inner ring centres and capsule radius
LIP_RC = 0.0137  # outer (lip) ring
TGT_RIM, NECK_LEN, LIP_LEN = 0.100, 0.035, 0.006
BORE = NECK_RC - NECK_WALL  # radius of the bore at the capsules
DEPTH_OK = 0.005
DEPTH_DISPENSE = 0.010  # the expert's tip depth below the rim when it squeezes
DEPTH_IN = 0.003  # tip counts as inside the neck below this
V_OK = 0.8
SPILL_MAX = 0.1
SUB_MIN = 0.001  # tip counts as submerged this far below the surface
REGION_CENTER = (0.0, 0.15)


def dropper_xml(pos, quat) -> str:
    glass = 'rgba="0.8 0.9 1 0.5"'
    # inertia above a real 10 g dropper's: the weld's stiffness scales with it, and at the real value the
    # thumb's push twisted the dropper in the hand
    return (
        f'<body name="dropper" pos="{pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f}" '
        f'quat="{quat[0]} {quat[1]} {quat[2]} {quat[3]}"><freejoint name="dropper"/>'
        '<inertial pos="0 0 0.06" mass="0.01" diaginertia="2e-5 2e-5 5e-6"/>'
        '<site name="tip" pos="0 0 0" size="0.001"/>'
        f'<geom name="dropper_tip" type="capsule" size="{R_TIP}" fromto="0 0 {R_TIP} 0 0 {TIP_TOP}" '
        f'contype="{BIT_A}" conaffinity="0" friction="0.3 0.005 0.0001" {CONTACT} {glass}/>'
        f'<geom name="dropper_barrel" type="capsule" size="{R_BARREL}" fromto="0 0 {BARREL[0]} 0 0 {BARREL[1]}" '
        f'contype="{BIT_A}" conaffinity="0" friction="0.3 0.005 0.0001" {CONTACT} {glass}/>'
        f'<geom type="ellipsoid" size="{BULB[0]} {BULB[1]} {BULB[2]}" pos="0 0 {Z_BULB}" contype="0" '
        f'conaffinity="0" {RUBBER}/>' + thumb_wall_xml("bulb", Z_BULB, BULB[1]) + "</body>\n"
    )


def beaker_xml() -> str:
    glass = "0.8 0.9 1 0.35"
    g = capsule_ring(SRC_N, SRC_R + SRC_WALL, SRC_WALL, SRC_FLOOR, SRC_RIM - SRC_WALL, BIT_A, glass)
    return (
        '<body name="beaker" pos="0 0 0.75">'
        '<joint name="beaker_x" type="slide" axis="1 0 0" frictionloss="20" damping="50" armature="1"/>'
        '<joint name="beaker_y" type="slide" axis="0 1 0" frictionloss="20" damping="50" armature="1"/>'
        '<inertial pos="0 0 0.02" mass="0.3" diaginertia="1e-4 1e-4 1e-4"/>'
        f'<site name="beaker_floor" pos="0 0 {SRC_FLOOR}" size="0.001"/>'
        f'<site name="beaker_rim" pos="0 0 {SRC_RIM}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def flask_xml() -> str:
    glass = "0.8 0.9 1 0.4"
    z1 = TGT_RIM - NECK_WALL
    g = capsule_ring(NECK_N, NECK_RC, NECK_WALL, z1 - NECK_LEN, z1, BIT_A, glass)
    g += capsule_ring(NECK_N, LIP_RC, NECK_WALL, z1 - LIP_LEN, z1, BIT_A, glass)
    belly_h = (z1 - NECK_LEN) / 2
    g.append(
        f'<geom type="ellipsoid" size="0.035 0.035 {belly_h:.4f}" pos="0 0 {belly_h:.4f}" contype="0" '
        f'conaffinity="0" rgba="{glass}"/>'
    )
    return (
        '<body name="flask" pos="0 0 0.75">'
        '<joint name="flask_x" type="slide" axis="1 0 0" frictionloss="20" damping="50" armature="1"/>'
        '<joint name="flask_y" type="slide" axis="0 1 0" frictionloss="20" damping="50" armature="1"/>'
        '<inertial pos="0 0 0.04" mass="0.2" diaginertia="1e-4 1e-4 1e-4"/>'
        f'<site name="rim" pos="0 0 {TGT_RIM}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


class BulbDropperTransfer(ArmEnv):
    name = "bulb_dropper_transfer"
    view_object, view_target = ("dropper",), ("beaker", "flask")  # what its cameras must show (envs/cameras.py)
    platform = "ur5e_l20"
    instruction = "aspirate liquid from the beaker with the bulb dropper and dispense it into the flask"
    keep_robot_geoms = ("thumb_dist",)  # the only hand geom that touches anything: the bulb wall
    operator_interface = "master"  # long sequence with hand actuation (Section III-D)

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = TOLERANCE
        max_decisions: int = 150
        variation_m: tuple = (0.4, 0.2)

    # -- model ---------------------------------------------------------------------
    def _dropper_in_palm(self):
        """Dropper pose (tip position, quaternion) in the palm (= flange) frame: hanging from the pinch."""
        return tool_in_palm(Z_BULB)

    def objects(self):
        weld = hold_weld("hold", "l20_palm", "dropper", self._dropper_in_palm())
        body = self.table_plane() + dropper_xml((0.0, 0.2, 1.0), (1, 0, 0, 0)) + beaker_xml() + flask_xml()
        return Fragment(body, equality=[weld])

    def _ids(self, m):
        n = Names(m)
        self.dropper_q, self.bulb_q = n.qpos("dropper"), n.qpos("bulb")
        self.beaker_q, self.flask_q = n.qpos("beaker_x"), n.qpos("flask_x")  # x then y
        self.dropper_b, self.palm_b = n.body("dropper"), n.body("l20_palm")
        self.tip_site, self.rim_site = n.site("tip"), n.site("rim")
        self.floor_site = n.site("beaker_floor")
        self.weld = n.equality("hold")
        s = self.slots[0]
        self.hold_q = np.asarray(s.ee_qadr[3:])
        self.hand_q = {
            c: n.qpos(f"l20_{c}")
            for c in (
                "thumb_rot",
                "thumb_flex",
                "thumb_dist",
                "index_flex",
                "index_dist",
                "middle_flex",
                "middle_dist",
                "ring_flex",
                "ring_dist",
                "little_flex",
                "little_dist",
            )
        }
        self.table_z = self.scene_table_height()

    def start_tcp_offset(self):
        return np.array([[0.0, 0.0, -0.12]])  # dropper tip about 18 cm above the bench

    # -- reset ---------------------------------------------------------------------
    def initial_ee_command(self, s):
        return jnp.asarray(HOLD)  # the hand starts holding the dropper

    def reset_task(self, rng, qpos, info):
        kb, kf = jax.random.split(rng)
        c = jnp.asarray(REGION_CENTER)
        half = jnp.asarray(self.variation_m) / 2
        pb = c + jax.random.uniform(kb, (2,), minval=-half, maxval=half)
        cand = c + jax.random.uniform(kf, (8, 2), minval=-half, maxval=half)
        ok = jnp.linalg.norm(cand - pb, axis=-1) > 0.11
        pf = cand[jnp.argmax(ok)]
        qpos = qpos.at[self.beaker_q : self.beaker_q + 2].set(pb).at[self.flask_q : self.flask_q + 2].set(pf)
        s = self.slots[0]
        g0 = self.initial_ee_command(s)
        qpos = qpos.at[s.ee_qadr].set(g0 * s.ee_range)
        for f in ("thumb", "index", "middle", "ring", "little"):
            qpos = qpos.at[self.hand_q[f"{f}_dist"]].set(qpos[self.hand_q[f"{f}_flex"]])
        # dropper where the weld holds it
        dk = mjx.kinematics(self.mx, self._data0.replace(qpos=qpos))
        qpos = qpos.at[self.dropper_q : self.dropper_q + 7].set(held_pose(dk, self.palm_b, self._dropper_in_palm()))
        z = jnp.zeros(())
        info.update(v_src=z + V_SRC0, v_drop=z, v_tgt=z, v_spill=z, c_prev=z, phase=jnp.zeros((), jnp.int32))
        return qpos, info

    # -- physics: the hold -------------------------------------------------------------
    def holding(self, d):
        s = self.slots[0]
        return holding(d.qpos[self.hold_q], s.ee_range[3:])

    def _physics(self, d, targets):
        eq = d.eq_active.at[self.weld].set(d.eq_active[self.weld] & self.holding(d))
        return super()._physics(d.replace(eq_active=eq), targets)

    # -- geometry and liquid -------------------------------------------------------------
    def geometry(self, d, info):
        s = self.slots[0]
        tcp, R = self.tcp_world(d, s)
        tip = d.site_xpos[self.tip_site]
        rim = d.site_xpos[self.rim_site]
        floor = d.site_xpos[self.floor_site]
        surface = floor[2] + info["v_src"] * 1e-6 / (np.pi * SRC_R**2)
        lat_src = jnp.linalg.norm((tip - floor)[:2])
        lateral = jnp.linalg.norm((tip - rim)[:2])
        depth = rim[2] - tip[2]
        c = compression(d.qpos[self.bulb_q])
        return dict(
            tcp=tcp,
            R=R,
            tip=tip,
            rim=rim,
            floor=floor,
            surface=surface,
            lateral=lateral,
            depth=depth,
            lat_src=lat_src,
            compression=c,
            submerged=(tip[2] < surface - SUB_MIN) & (lat_src < SRC_R) & (tip[2] > floor[2] - 0.002),
            in_neck=(depth >= DEPTH_IN) & (lateral < BORE - R_TIP + 0.0005),
            held=d.eq_active[self.weld],
        )

    def task_update(self, d, info):
        g = self.geometry(d, info)
        info = dict(info)
        info = exchange(info, g["compression"], g["submerged"], g["in_neck"], "src", V_CAP)
        loaded = info["v_drop"] >= V_OK
        info["phase"] = jnp.where(info["v_tgt"] >= V_OK, 3, jnp.where(loaded, jnp.where(g["in_neck"], 2, 1), 0))
        return info

    def privileged(self, d, info):
        g = self.geometry(d, info)
        dq = d.qpos[self.dropper_q : self.dropper_q + 7]
        vol = jnp.stack([info["v_src"], info["v_drop"], info["v_tgt"], info["v_spill"]])
        return jnp.concatenate(
            [
                dq,
                g["tip"],
                g["floor"],
                g["surface"][None],
                g["compression"][None],
                vol,
                g["held"][None].astype(jnp.float32),
                info["phase"][None].astype(jnp.float32),
            ]
        )

    def offsets(self, d, info):
        """TCP to the dropper, tip to the source well's floor, tip to the target neck's rim."""
        g = self.geometry(d, info)
        return [d.qpos[self.dropper_q : self.dropper_q + 3] - g["tcp"], g["floor"] - g["tip"], g["rim"] - g["tip"]]

    def success(self, d, info):
        g = self.geometry(d, info)
        return (info["v_tgt"] >= V_OK) & (g["depth"] >= DEPTH_OK) & (g["lateral"] <= self.tolerance_m) & g["held"]

    def failed(self, d, info):
        return (info["v_spill"] > SPILL_MAX) | ~d.eq_active[self.weld]

    def task_metrics(self, d, info):
        g = self.geometry(d, info)
        return {
            "depth": g["depth"],
            "lateral": g["lateral"],
            "phase": info["phase"],
            "compression": g["compression"],
            "v_drop": info["v_drop"],
            "v_tgt": info["v_tgt"],
            "v_spill": info["v_spill"],
            "dropped": ~g["held"],
        }

    def operator_view(self, d, info):
        """Critical: dropper loaded, tip within 2 cm of the neck axis and not yet 5 mm into the neck.
        Progress: towards the dip point, then (loaded) towards the dispensing point, plus what is dispensed."""
        g = self.geometry(d, info)
        loaded = info["v_drop"] >= V_OK
        err = g["rim"] - g["tip"]
        dip = jnp.array([g["floor"][0], g["floor"][1], dip_z(g)])
        disp = g["rim"] - jnp.array([0.0, 0.0, DEPTH_DISPENSE])
        progress = (
            jnp.where(
                loaded,
                1.0 - jnp.linalg.norm(disp - g["tip"]),
                -jnp.linalg.norm(dip - g["tip"]) + 0.05 * g["compression"],
            )
            + 2.0 * info["v_tgt"] / V_STROKE
        )
        critical = loaded & (jnp.linalg.norm(err[:2]) < 0.02) & (g["depth"] < DEPTH_OK)
        return {"critical": critical, "error": err, "progress": progress}


def dip_z(g):
    """Expert's dip height for the tip: 7 mm under the surface, at least 3 mm above the beaker floor."""
    return jnp.maximum(g["surface"] - 0.007, g["floor"][2] + 0.003)


# -- scripted expert ------------------------------------------------------------
DEFAULT_PARAMS = {"squeeze": SQUEEZE_FLEX, "dispense_depth": DEPTH_DISPENSE}
TRAVEL_Z = TGT_RIM + 0.03  # tip height above the table for moves between vessels


def expert(env: BulbDropperTransfer, params, state, rng, horizon: int = 10):
    """Dip the tip into the beaker, squeeze and release the bulb there, lift, carry over the flask (plus the
    injected lateral error), lower the tip 10 mm into the neck, squeeze."""
    d, info = state.data, state.info
    s = env.slots[0]
    g = env.geometry(d, info)
    tip, c = g["tip"], g["compression"]
    travel = env.table_z + TRAVEL_Z
    loaded = info["v_drop"] >= V_OK + 0.05
    squeezing = info["arms"][0].g[1] > 0.5 * (HOLD[1] + params["squeeze"])

    def towards(goal_xy, goal_z, rim_z, near):
        return vessel_goal(tip, goal_xy, goal_z, rim_z, near, travel)

    # empty: to the dip point, squeeze there, release there
    dip_xy = g["floor"][:2]
    goal_a, e_a = towards(dip_xy, dip_z(g), env.table_z + SRC_RIM, 0.003)
    at_dip = (e_a < 0.004) & (tip[2] < g["surface"] - 0.003)
    thumb_a = jnp.where(at_dip, jnp.where(squeezing, jnp.where(c < 0.95, 1.0, 0.0), jnp.where(c > 0.05, 0.0, 1.0)), 0.0)
    goal_a = jnp.where(at_dip, tip, goal_a)
    # loaded: over the neck (plus error), down into it, squeeze once deep enough
    aim = g["rim"][:2] + lateral_offset(state, params["lateral_error_m"])[:2]
    inside = (g["depth"] > DEPTH_IN) & (g["lateral"] < BORE)
    goal_b, e_b = towards(aim, g["rim"][2] - params["dispense_depth"], g["rim"][2], 0.001)
    # once in the neck the bore guides the tip: straight down, no lateral push on the glass
    goal_b = jnp.where(inside, jnp.concatenate([tip[:2], g["rim"][2:] - params["dispense_depth"]]), goal_b)
    thumb_b = jnp.where((g["lateral"] < BORE) & (g["depth"] > params["dispense_depth"] - 0.001), 1.0, 0.0)
    goal = jnp.where(loaded, goal_b, goal_a)
    thumb = jnp.where(loaded, thumb_b, thumb_a)
    slow = jnp.where(
        loaded, (e_b < 0.003) & (tip[2] < g["rim"][2] + 0.03), (e_a < 0.004) & (tip[2] < env.table_z + SRC_RIM + 0.01)
    )
    vmax = jnp.where(slow, 0.004, 0.01)
    arm = env.arm_deltas(d, s, tip, g["R"], goal, vmax, horizon)
    hand = jnp.asarray(HOLD).at[1].set(jnp.where(thumb > 0.5, params["squeeze"], HOLD[1]))
    return jnp.concatenate([arm, jnp.broadcast_to(hand, (horizon, 6))], -1)


ENV = BulbDropperTransfer
