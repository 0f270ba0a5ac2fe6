"""Pipette transfer and ejection (UR5e + LinkerHand L20): draw liquid from one tube of a 2 x 4 rack,
dispense it into another, eject the used tip into the waste bin.

The paper (Section IV-A): "The robot transfers liquid and ejects the used pipette tip. The long
sequence requires visually guided coordination of hand state and end-effector motion while limiting
accumulated error." Contact-free, +-5 mm (Table II); the failure modes are rim collisions and spillage.

The pipette is held in the hand's pinch as the bulb dropper is (envs/liquid.py): a weld to the palm,
released for good when the holding fingers open. Its plunger button is the thumb-side wall on a spring
(5 mm stroke, 1 mL displaced), pressed by the thumb tip, so the plunger's travel is measured, not
commanded. The liquid is an abstract volume in the task state, moved by the plunger as the dropper's
bulb moves it (``liquid.exchange``): pressed and released with the tip submerged in the source tube
draws liquid; pressed with the tip inside the target tube dispenses; pressed anywhere else spills.

Geometry. The tip is its own body (a slim 65 mm capsule of radius 1.5 mm under a wider 15 mm collar),
welded to the pipette's nozzle. Each tube is a ring of 12 vertical capsules (radius 2.5 mm, centres
9 mm off the axis: a 6.5 mm bore) with a lip ring outside it (centres 12.5 mm off) and a floor: the
tip enters 5.0 mm (facing a capsule) to 5.4 mm (between two) off the axis, the tolerance; one 10 mm
off (twice the tolerance) lands on the rim and is stopped there, so the liquid is never reached or
never delivered (rim collision, physical). The 2 x 4 rack holds the tubes at a 32 mm pitch; the
source and the target are two different holes chosen per reset.

Ejection. The index finger works the ejector: its measured flexion above ``EJECT_FLEX`` releases the
tip's weld for good (a rule standing in for the ejector's mechanism; the index touches nothing). The
tip then falls under gravity and must come to rest inside the waste bin, an open box of 6 x 6 cm
standing beside the rack.

Failure modes:
- rim collision: as above; the episode runs out with the tip on a rim;
- spillage: pressing the plunger before the tip is inside the target tube (or during transport) spills
  the load; more than 0.1 mL spilled ends the episode;
- timing: releasing the plunger after the tip has left the liquid draws air, so the load is short;
- ejecting before the liquid is delivered, or over anything but the bin (the tip lands outside it),
  ends the episode; so does opening the holding fingers (the pipette is dropped).

Success: at least 0.8 mL dispensed into the target tube, the tip ejected and lying inside the bin, the
pipette still held, no more than 0.1 mL spilled. Sparse reward.

Simplified (stated plainly): the episode starts with a tip on the nozzle (issue 31 models the tip's
attachment as its own task, pipette_tip_attachment); only the thumb tip touches the plunger; the rack,
the two tubes and the bin are fixtures placed at reset (mocap bodies; the other six tubes are drawn
and collide with nothing); the tip is a straight capsule, not a cone, so a tip 5 mm off the axis fits
down to the liquid; no meniscus, drops or surface tension.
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

TOLERANCE = 0.005
# pipette and tip, in the pipette's frame: origin at the tip's lowest point, z up the barrel
R_TIP, TIP_LOW = 0.0015, 0.065  # the slim part that enters the tubes
R_COLLAR, TIP_TOP = 0.003, 0.080
R_BARREL, BARREL = 0.0045, (0.075, 0.115)
Z_GRIP = 0.130  # the handle's centre (where the thumb presses the plunger button) above the tip
GRIP = (0.0075, 0.0075, 0.015)  # handle half sizes (visual)
V_CAP = 1.2  # mL the tip holds
# hand commands [thumb_rot, thumb_flex, index, middle, ring, little]
HOLD = (1.0, 0.18, 0.2, 0.5, 0.5, 0.5)
PRESS_FLEX = 0.45  # thumb flexion that presses the plunger to the end of its stroke
EJECT_CMD, EJECT_FLEX = 1.0, 0.75  # index command that ejects, and the measured flexion that releases
# tubes: inner ring (bore), lip ring, rim and floor heights above the table
TUBE_N, TUBE_RC, TUBE_WALL = 12, 0.009, 0.0025
LIP_RC, LIP_LEN = 0.0125, 0.006
TUBE_RIM, TUBE_FLOOR = 0.060, 0.003
BORE = TUBE_RC - TUBE_WALL
PITCH, ROWS, COLS = 0.032, 2, 4
V_SRC0 = 3.0  # mL in the source tube
# waste bin: inner half width, wall thickness, height; its centre this far beside the rack's
BIN_HALF, BIN_WALL, BIN_H = 0.03, 0.003, 0.05
BIN_OFFSET = 0.16
DEPTH_OK = 0.005
DEPTH_DISPENSE = 0.015  # the expert's tip depth below the target's rim when it presses
DIP = 0.012  # the expert's tip depth under the surface while it draws (the level falls 7.5 mm per mL)
DEPTH_IN = 0.003  # tip counts as inside a tube below this
V_OK = 0.8
SPILL_MAX = 0.1
SUB_MIN = 0.001  # tip counts as submerged this far below the surface
REGION_CENTER = (0.0, 0.15)
TRAVEL_Z = TUBE_RIM + 0.03  # tip height above the table for moves between vessels
GLASS = "0.8 0.9 1 0.45"


def holes() -> np.ndarray:
    """Hole centres of the rack in its frame, row-major [8, 2]."""
    x = (np.arange(COLS) - (COLS - 1) / 2) * PITCH
    y = (np.arange(ROWS) - (ROWS - 1) / 2) * PITCH
    return np.array([[a, b] for b in y for a in x])


def pipette_xml(pos, quat) -> str:
    grey = 'rgba="0.85 0.85 0.8 1"'
    clear = 'rgba="0.95 0.95 0.9 0.7"'
    # inertia above a real pipette's, as the dropper's: the weld's stiffness scales with it
    pipette = (
        f'<body name="pipette" pos="{pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f}" '
        f'quat="{quat[0]} {quat[1]} {quat[2]} {quat[3]}"><freejoint name="pipette"/>'
        '<inertial pos="0 0 0.1" mass="0.01" diaginertia="2e-5 2e-5 5e-6"/>'
        '<site name="tip" pos="0 0 0" size="0.001"/>'
        f'<geom name="pipette_barrel" type="capsule" size="{R_BARREL}" fromto="0 0 {BARREL[0]} 0 0 {BARREL[1]}" '
        f'contype="{BIT_A}" conaffinity="0" friction="0.3 0.005 0.0001" {CONTACT} {grey}/>'
        f'<geom type="box" size="{GRIP[0]} {GRIP[1]} {GRIP[2]}" pos="0 0 {Z_GRIP}" contype="0" conaffinity="0" {grey}/>'
        f'<geom type="cylinder" size="0.004 0.004" pos="0 0 {Z_GRIP + GRIP[2] + 0.004}" contype="0" '
        f'conaffinity="0" {RUBBER}/>' + thumb_wall_xml("plunger", Z_GRIP, GRIP[1]) + "</body>\n"
    )
    tip = (
        f'<body name="pipette_tip" pos="{pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f}" '
        f'quat="{quat[0]} {quat[1]} {quat[2]} {quat[3]}"><freejoint name="pipette_tip"/>'
        '<inertial pos="0 0 0.04" mass="0.002" diaginertia="1e-6 1e-6 1e-8"/>'
        '<site name="tip_centre" pos="0 0 0.04" size="0.001"/>'
        f'<geom name="tip_low" type="capsule" size="{R_TIP}" fromto="0 0 {R_TIP} 0 0 {TIP_LOW}" '
        f'contype="{BIT_A}" conaffinity="0" friction="0.3 0.005 0.0001" {CONTACT} {clear}/>'
        f'<geom name="tip_collar" type="capsule" size="{R_COLLAR}" fromto="0 0 {TIP_LOW} 0 0 {TIP_TOP}" '
        f'contype="{BIT_A}" conaffinity="0" friction="0.3 0.005 0.0001" {CONTACT} {clear}/>'
        "</body>\n"
    )
    return pipette + tip


def tube_xml(name: str) -> str:
    z1 = TUBE_RIM - TUBE_WALL
    g = capsule_ring(TUBE_N, TUBE_RC, TUBE_WALL, TUBE_FLOOR, z1, BIT_A, GLASS)
    g += capsule_ring(TUBE_N, LIP_RC, TUBE_WALL, z1 - LIP_LEN, z1, BIT_A, GLASS)
    g.append(
        f'<geom type="box" size="{TUBE_RC} {TUBE_RC} 0.0015" pos="0 0 {TUBE_FLOOR - 0.0015}" contype="0" '
        f'conaffinity="{BIT_A}" {CONTACT} rgba="{GLASS}"/>'
    )
    return (
        f'<body name="{name}" mocap="true" pos="0 0 0.75">'
        f'<site name="{name}_rim" pos="0 0 {TUBE_RIM}" size="0.001"/>'
        f'<site name="{name}_floor" pos="0 0 {TUBE_FLOOR}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def rack_xml() -> str:
    w = (COLS * PITCH / 2, ROWS * PITCH / 2)
    g = [
        f'<geom type="box" size="{w[0]:.4f} {w[1]:.4f} 0.003" pos="0 0 0.035" contype="0" conaffinity="0" '
        'rgba="0.2 0.45 0.8 0.6"/>',
        f'<geom type="box" size="{w[0]:.4f} {w[1]:.4f} 0.003" pos="0 0 0.003" contype="0" conaffinity="0" '
        'rgba="0.2 0.45 0.8 0.6"/>',
    ]
    for x, y in holes():  # the six tubes that are neither source nor target: drawn only
        g.append(
            f'<geom type="cylinder" size="{TUBE_RC + TUBE_WALL} {TUBE_RIM / 2}" pos="{x:.4f} {y:.4f} {TUBE_RIM / 2}" '
            f'contype="0" conaffinity="0" rgba="0.8 0.9 1 0.15"/>'
        )
    return '<body name="rack" mocap="true" pos="0 0 0.75">' + "".join(g) + "</body>\n"


def bin_xml() -> str:
    h, t, z = BIN_HALF + BIN_WALL, BIN_WALL, BIN_H / 2
    walls = [((h, 0), (t, h)), ((-h, 0), (t, h)), ((0, h), (h, t)), ((0, -h), (h, t))]
    g = [
        f'<geom type="box" size="{s[0]} {s[1]} {z}" pos="{p[0]} {p[1]} {z}" contype="0" conaffinity="{BIT_A}" '
        f'{CONTACT} rgba="0.3 0.3 0.3 1"/>'
        for p, s in walls
    ]
    return (
        '<body name="waste_bin" mocap="true" pos="0 0 0.75">'
        f'<site name="bin_top" pos="0 0 {BIN_H}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


class PipetteTransferAndEjection(ArmEnv):
    name = "pipette_transfer_and_ejection"
    view_object, view_target = ("pipette", "pipette_tip"), ("src_tube", "tgt_tube", "waste_bin")
    platform = "ur5e_l20"
    instruction = "transfer the liquid from the marked tube to the empty one with the pipette, then eject the tip"
    keep_robot_geoms = ("thumb_dist",)  # the only hand geom that touches anything: the plunger button
    operator_interface = "master"  # long sequence with hand actuation (Section III-D)

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = TOLERANCE
        max_decisions: int = 220
        variation_m: tuple = (0.2, 0.1)

    # -- model ---------------------------------------------------------------------
    def _pipette_in_palm(self):
        """Pipette pose (tip position, quaternion) in the palm (= flange) frame: held at the pinch."""
        return tool_in_palm(Z_GRIP)

    def objects(self):
        hold = hold_weld("hold", "l20_palm", "pipette", self._pipette_in_palm())
        tip_on = hold_weld("tip_on", "pipette", "pipette_tip", (np.zeros(3), (1, 0, 0, 0)))
        body = (
            self.table_plane()
            + pipette_xml((0.0, 0.2, 1.0), (1, 0, 0, 0))
            + rack_xml()
            + tube_xml("src_tube")
            + tube_xml("tgt_tube")
            + bin_xml()
        )
        return Fragment(body, equality=[hold, tip_on])

    def _ids(self, m):
        n = Names(m)
        self.pipette_q, self.tip_q, self.plunger_q = n.qpos("pipette"), n.qpos("pipette_tip"), n.qpos("plunger")
        self.pipette_b, self.palm_b = n.body("pipette"), n.body("l20_palm")
        self.tip_site, self.tip_centre = n.site("tip"), n.site("tip_centre")
        self.src_rim, self.src_floor = n.site("src_tube_rim"), n.site("src_tube_floor")
        self.tgt_rim, self.bin_top = n.site("tgt_tube_rim"), n.site("bin_top")
        self.mocaps = {k: n.mocap(k) for k in ("rack", "src_tube", "tgt_tube", "waste_bin")}
        self.weld, self.tip_weld = n.equality("hold"), n.equality("tip_on")
        s = self.slots[0]
        self.hold_q, self.index_q = np.asarray(s.ee_qadr[3:]), int(s.ee_qadr[2])
        fingers = ("thumb", "index", "middle", "ring", "little")
        self.hand_q = {f: (n.qpos(f"l20_{f}_flex"), n.qpos(f"l20_{f}_dist")) for f in fingers}
        self.table_z = self.scene_table_height()

    def start_tcp_offset(self):
        return np.array([[0.0, 0.0, -0.09]])  # tip about 18 cm above the bench

    # -- reset ---------------------------------------------------------------------
    def initial_ee_command(self, s):
        return jnp.asarray(HOLD)  # the hand starts holding the pipette

    def reset_task(self, rng, qpos, info):
        kr, ks, kt, kb, ky = jax.random.split(rng, 5)
        half = jnp.asarray(self.variation_m) / 2
        rack = jnp.asarray(REGION_CENTER) + jax.random.uniform(kr, (2,), minval=-half, maxval=half)
        src = jax.random.randint(ks, (), 0, ROWS * COLS)
        tgt = (src + jax.random.randint(kt, (), 1, ROWS * COLS)) % (ROWS * COLS)
        side = jnp.where(jax.random.bernoulli(kb), 1.0, -1.0)
        bin_xy = rack + jnp.array([side * BIN_OFFSET, jax.random.uniform(ky, (), minval=-0.03, maxval=0.03)])
        h = jnp.asarray(holes())
        info.update(rack_xy=rack, src_xy=rack + h[src], tgt_xy=rack + h[tgt], bin_xy=bin_xy, src=src, tgt=tgt)
        s = self.slots[0]
        g0 = self.initial_ee_command(s)
        qpos = qpos.at[s.ee_qadr].set(g0 * s.ee_range)
        for flex, dist in self.hand_q.values():
            qpos = qpos.at[dist].set(qpos[flex])
        # pipette where the palm weld holds it, the tip where the nozzle weld holds it
        dk = mjx.kinematics(self.mx, self._data0.replace(qpos=qpos))
        pose = held_pose(dk, self.palm_b, self._pipette_in_palm())
        qpos = qpos.at[self.pipette_q : self.pipette_q + 7].set(pose).at[self.tip_q : self.tip_q + 7].set(pose)
        z = jnp.zeros(())
        info.update(v_src=z + V_SRC0, v_drop=z, v_tgt=z, v_spill=z, c_prev=z, phase=jnp.zeros((), jnp.int32))
        return qpos, info

    def place_mocap(self, d, info):
        z = self.table_z
        pos = d.mocap_pos
        for k, xy in (("rack", "rack_xy"), ("src_tube", "src_xy"), ("tgt_tube", "tgt_xy"), ("waste_bin", "bin_xy")):
            pos = pos.at[self.mocaps[k]].set(jnp.concatenate([info[xy], jnp.array([z])]))
        return d.replace(mocap_pos=pos)

    # -- physics: the hold and the ejector ---------------------------------------------
    def holding(self, d):
        return holding(d.qpos[self.hold_q], self.slots[0].ee_range[3:])

    def ejecting(self, d):
        return d.qpos[self.index_q] / self.slots[0].ee_range[2] > EJECT_FLEX

    def _physics(self, d, targets):
        eq = d.eq_active
        eq = eq.at[self.weld].set(eq[self.weld] & self.holding(d))
        eq = eq.at[self.tip_weld].set(eq[self.tip_weld] & ~self.ejecting(d))
        return super()._physics(d.replace(eq_active=eq), targets)

    # -- geometry and liquid -------------------------------------------------------------
    def geometry(self, d, info):
        tcp, R = self.tcp_world(d, self.slots[0])
        tip = d.site_xpos[self.tip_site]
        src_rim, floor, tgt_rim = d.site_xpos[self.src_rim], d.site_xpos[self.src_floor], d.site_xpos[self.tgt_rim]
        surface = floor[2] + info["v_src"] * 1e-6 / (np.pi * BORE**2)
        src_lateral, lateral = jnp.linalg.norm((tip - src_rim)[:2]), jnp.linalg.norm((tip - tgt_rim)[:2])
        src_depth, depth = src_rim[2] - tip[2], tgt_rim[2] - tip[2]
        tip_on = d.eq_active[self.tip_weld]
        centre, bin_top = d.site_xpos[self.tip_centre], d.site_xpos[self.bin_top]
        over_bin = jnp.all(jnp.abs(centre[:2] - bin_top[:2]) < BIN_HALF)
        return dict(
            tcp=tcp,
            R=R,
            tip=tip,
            src_rim=src_rim,
            floor=floor,
            tgt_rim=tgt_rim,
            bin_top=bin_top,
            surface=surface,
            lateral=lateral,
            depth=depth,
            src_lateral=src_lateral,
            src_depth=src_depth,
            compression=compression(d.qpos[self.plunger_q]),
            submerged=tip_on & (tip[2] < surface - SUB_MIN) & _in_bore(src_lateral) & (tip[2] > floor[2] - 0.002),
            in_target=tip_on & (depth >= DEPTH_IN) & _in_bore(lateral),
            held=d.eq_active[self.weld],
            tip_on=tip_on,
            in_bin=~tip_on & over_bin & (centre[2] < bin_top[2]),
            # ejected and come down anywhere but over the bin (beside it, into a tube)
            lost=~tip_on & ~over_bin & (centre[2] < self.table_z + TUBE_RIM + 0.01),
        )

    def task_update(self, d, info):
        g = self.geometry(d, info)
        info = exchange(info, g["compression"], g["submerged"], g["in_target"], "src", V_CAP)
        done = info["v_tgt"] >= V_OK
        loaded = jnp.where(g["in_target"], 2, jnp.where(info["v_drop"] >= V_OK, 1, 0))
        info["phase"] = jnp.where(~g["tip_on"], 4, jnp.where(done, 3, loaded)).astype(jnp.int32)
        return info

    def privileged(self, d, info):
        g = self.geometry(d, info)
        vol = jnp.stack([info["v_src"], info["v_drop"], info["v_tgt"], info["v_spill"]])
        flags = jnp.stack([g["held"], g["tip_on"]]).astype(jnp.float32)
        return jnp.concatenate(
            [
                d.qpos[self.pipette_q : self.pipette_q + 7],
                g["tip"],
                g["floor"],
                g["tgt_rim"],
                g["bin_top"],
                g["surface"][None],
                g["compression"][None],
                vol,
                flags,
                info["phase"][None].astype(jnp.float32),
            ]
        )

    def offsets(self, d, info):
        """Tip to the source tube's rim, to the target's rim, to the top of the bin."""
        g = self.geometry(d, info)
        return [g["src_rim"] - g["tip"], g["tgt_rim"] - g["tip"], g["bin_top"] - g["tip"]]

    def success(self, d, info):
        g = self.geometry(d, info)
        return (info["v_tgt"] >= V_OK) & g["in_bin"] & g["held"] & (info["v_spill"] <= SPILL_MAX)

    def failed(self, d, info):
        g = self.geometry(d, info)
        early = ~g["tip_on"] & (info["v_tgt"] < V_OK)
        return (info["v_spill"] > SPILL_MAX) | ~g["held"] | early | g["lost"]

    def task_metrics(self, d, info):
        g = self.geometry(d, info)
        return {
            "depth": g["depth"],
            "lateral": g["lateral"],
            "src_depth": g["src_depth"],
            "src_lateral": g["src_lateral"],
            "phase": info["phase"],
            "compression": g["compression"],
            "v_drop": info["v_drop"],
            "v_tgt": info["v_tgt"],
            "v_spill": info["v_spill"],
            "dropped": ~g["held"],
            "ejected": ~g["tip_on"],
            "in_bin": g["in_bin"],
        }

    def operator_view(self, d, info):
        """Critical: entering the tube the task is at (the source while empty, the target while loaded),
        the tip within 2 cm of its axis and not yet 5 mm in. Progress: towards the dip point, then the
        dispensing point, then over the bin, plus what is dispensed and the ejection."""
        g = self.geometry(d, info)
        loaded, done = info["v_drop"] >= V_OK, info["v_tgt"] >= V_OK
        at_src = ~loaded & ~done
        rim = jnp.where(at_src, g["src_rim"], g["tgt_rim"])
        err = rim - g["tip"]
        dip = jnp.array([g["floor"][0], g["floor"][1], dip_z(g)])
        disp = g["tgt_rim"] - jnp.array([0.0, 0.0, DEPTH_DISPENSE])
        over_bin = g["bin_top"] + jnp.array([0.0, 0.0, TRAVEL_Z - BIN_H])
        progress = (
            jnp.where(
                done,
                2.0 - jnp.linalg.norm(over_bin - g["tip"]) + (~g["tip_on"]),
                jnp.where(loaded, 1.0 - jnp.linalg.norm(disp - g["tip"]), -jnp.linalg.norm(dip - g["tip"])),
            )
            + 0.05 * g["compression"] * at_src
            + 2.0 * info["v_tgt"] / V_STROKE
        )
        depth = jnp.where(at_src, g["src_depth"], g["depth"])
        critical = ~done & (jnp.linalg.norm(err[:2]) < 0.02) & (depth < DEPTH_OK)
        return {"critical": critical, "error": err, "progress": progress}


def _in_bore(lateral):
    """The tip's axis this far off a tube's lies inside its bore (with 0.5 mm to spare for contact)."""
    return lateral < BORE - R_TIP + 0.0005


def dip_z(g):
    """Expert's dip height for the tip: ``DIP`` under the surface, at least 3 mm above the tube's floor."""
    return jnp.maximum(g["surface"] - DIP, g["floor"][2] + 0.003)


# -- scripted expert ------------------------------------------------------------
DEFAULT_PARAMS = {"press": PRESS_FLEX, "dispense_depth": DEPTH_DISPENSE}


def expert(env: PipetteTransferAndEjection, params, state, rng, horizon: int = 10):
    """Over the source tube (plus the injected lateral error), down into it, press and release the
    plunger under the surface; up, over the target (plus the error), 15 mm into it, press; up, over the
    bin, eject."""
    d, info = state.data, state.info
    s = env.slots[0]
    g = env.geometry(d, info)
    tip, c = g["tip"], g["compression"]
    travel = env.table_z + TRAVEL_Z
    loaded = info["v_drop"] >= V_OK + 0.05
    done = info["v_tgt"] >= V_OK
    pressing = info["arms"][0].g[1] > 0.5 * (HOLD[1] + params["press"])
    err = lateral_offset(state, params["lateral_error_m"])[:2]

    def into(rim, lateral, goal_z):
        """Tip goal into a tube: aligned over it (plus the error), then down; once inside, the bore
        guides the tip: straight down, no lateral push on the glass."""
        goal, e = vessel_goal(tip, rim[:2] + err, goal_z, rim[2], 0.001, travel)
        inside = (rim[2] - tip[2] > DEPTH_IN) & (lateral < BORE)
        return jnp.where(inside, jnp.concatenate([tip[:2], goal_z[None]]), goal), e, inside

    # empty: into the source, press and release there
    goal_a, e_a, in_a = into(g["src_rim"], g["src_lateral"], dip_z(g))
    at_dip = in_a & (tip[2] < g["surface"] - 0.005)
    thumb_a = jnp.where(at_dip, jnp.where(pressing, jnp.where(c < 0.95, 1.0, 0.0), jnp.where(c > 0.05, 0.0, 1.0)), 0.0)
    goal_a = jnp.where(at_dip, tip, goal_a)
    # loaded: into the target, press once deep enough
    goal_b, e_b, _ = into(g["tgt_rim"], g["lateral"], g["tgt_rim"][2] - params["dispense_depth"])
    thumb_b = jnp.where((g["lateral"] < BORE) & (g["depth"] > params["dispense_depth"] - 0.001), 1.0, 0.0)
    # delivered: up and over the bin, eject there (the plunger stays pressed until the tip is out)
    goal_c, e_c = vessel_goal(tip, g["bin_top"][:2], travel, g["bin_top"][2], 0.01, travel)
    eject = (e_c < 0.01) & (jnp.abs(tip[2] - travel) < 0.01)
    thumb_c = (g["depth"] > 0.0) & (g["lateral"] < BORE)
    goal = jnp.where(done, goal_c, jnp.where(loaded, goal_b, goal_a))
    thumb = jnp.where(done, thumb_c, jnp.where(loaded, thumb_b, thumb_a))
    slow = jnp.where(
        done, e_c < 0.01, jnp.where(loaded, e_b < 0.003, e_a < 0.003) & (tip[2] < env.table_z + TUBE_RIM + 0.03)
    )
    arm = env.arm_deltas(d, s, tip, g["R"], goal, jnp.where(slow, 0.004, 0.01), horizon)
    hand = jnp.asarray(HOLD).at[1].set(jnp.where(thumb > 0.5, params["press"], HOLD[1]))
    hand = hand.at[2].set(jnp.where(done & (eject | ~g["tip_on"]), EJECT_CMD, HOLD[2]))
    return jnp.concatenate([arm, jnp.broadcast_to(hand, (horizon, 6))], -1)


ENV = PipetteTransferAndEjection
