"""Tube brushing (two UR5e + PGI-140-80): one arm holds a test tube, the other brushes its bore.

Both objects lie on the table along the world x axis: the tube (left arm's
side, 10 x 10 cm) with its mouth towards the right arm, the brush (right
arm's side, 15 x 10 cm) with its tip towards the tube. Each arm grasps its
object top-down; the left arm lifts the tube to a hold pose in the middle of
the table, the right arm brings the brush tip in front of the mouth, inserts
it along the tube axis and strokes it in and out.

Geometry (bimanual coordination, +-3.25 mm; Table II). The tube is 16 mm
outer diameter, 150 mm long; its bore (radius 7 mm) is a ring of 12 wall
boxes whose inner faces are tangent to the bore circle and whose flat end
faces form the rim, with a bottom plate 142 mm in. The brush tip is a flat
ring of 12 spheres (radius 0.5 mm, outer radius 3.75 mm) in front of the
bristles, so the radial clearance is 3.25 mm (up to 3.4 mm between ring
spheres and polygon corners): a tip within 3.25 mm of the tube axis enters,
one 6.5 mm off lands on the rim face and jams; no lead-in. Only the tip ring
collides with the bore (its own contact bit, frictionless, condim 1); the
bristles and the wire core are visual, so brushing drag is not modelled.

Failure modes:
- rim collision (the paper's "edge collisions that obstruct insertion"):
  physical, as above.
- tube slipping in the holding grasp. The tube is held at the gripper's
  40 N minimum (glass). MuJoCo's soft friction lets a loaded grasp creep
  instead of sticking up to mu N: about 0.1 mm/s under the tube's own
  weight, several mm/s under the few newtons of a tip pressed on the rim.
  A tip that strikes the rim (``rim_hit``) so shoves the tube through the
  jaws, and one that keeps pushing and retrying loses it: a tube that has
  slid more than 20 mm in the grasp (``slip``), or has left it, ends the
  episode (failed).
- either object dropped after being lifted: failed.

Success: three strokes counted in the task state (a stroke is the tip
reaching 100 mm deep after having been out to 40 mm or less, the first
insertion included), the tip at least 100 mm deep, its lateral offset from
the tube axis within 3.25 mm, the tube still held. Sparse reward.

Simplified: objects lie on the table instead of standing in racks;
orientations are not randomised; the arms keep their home tool orientation
(the tube's attitude in the grasp is measured, not corrected); the shaft
behind the tip does not collide with the tube, nor the bore with anything
but the tip ring; the glass does not break.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from robots.sim import Names

from .arm_env import ArmEnv
from .geometry import BIT_PAD

BIT_BORE = 32  # tip ring vs bore walls only (the table plane ignores it)
R_OUT, R_IN = 0.008, 0.007  # tube radii
TUBE_LEN = 0.150
BOTTOM = 0.142  # inner bottom, from the mouth
N_WALL = 12
WALL_HALF = 0.001  # radial half thickness of the wall boxes (7-9 mm: the rim face)
CLEARANCE = 0.00325
TIP_R = R_IN - CLEARANCE  # outer radius of the tip ring
RHO = 0.0005
N_TIP = 12
HEAD_LEN = 0.070  # bristles behind the tip
HANDLE_R = 0.008
HANDLE = (0.080, 0.190)  # handle span along the brush, from the tip
GRASP_TUBE = -0.075  # left TCP along the tube (from the mouth) at the grasp: its centre of mass
GRASP_BRUSH = 0.130  # right TCP along the brush (from the tip): its centre of mass
GRASP_DZ = 0.020  # TCP above the object axis at the grasp (fingertips clear the table)
DEEP, SHALLOW = 0.100, 0.040  # stroke depths of the tip
N_STROKES = 3
SLIP_FAIL = 0.020
STANDOFF = 0.030  # tip in front of the mouth before insertion
ENTRY = 0.006  # the slow, aligned entry starts this far in front of the mouth
TUBE_REGION = (-0.30, 0.15)  # mouth, left variation centre
BRUSH_REGION = (0.10, 0.15)  # tip, right variation centre
HOLD_MOUTH = (-0.10, 0.15, 0.10)  # the mouth's hold pose (z above the table)
CONTACT = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'


def tube_xml() -> str:
    half = (TUBE_LEN - 2 * R_OUT) / 2
    g = [
        f'<geom name="tube_glass" type="capsule" size="{R_OUT} {half}" pos="{-TUBE_LEN / 2} 0 0" '
        f'euler="0 1.5707963 0" contype="{BIT_PAD}" conaffinity="0" '
        f'{CONTACT} rgba="0.8 0.9 1 0.3"/>'
    ]
    r = R_IN + WALL_HALF
    half_w = (R_IN + 2 * WALL_HALF) * np.tan(np.pi / N_WALL) * 1.05
    for i in range(N_WALL):
        a = 2 * np.pi * i / N_WALL
        # box local x along the tube, y radial, z tangential
        q = (np.cos(a / 2), np.sin(a / 2), 0.0, 0.0)
        g.append(
            f'<geom type="box" size="{BOTTOM / 2} {WALL_HALF} {half_w:.6f}" pos="{-BOTTOM / 2} '
            f'{r * np.cos(a):.6f} {r * np.sin(a):.6f}" quat="{q[0]:.8f} {q[1]:.8f} 0 0" contype="0" '
            f'conaffinity="{BIT_BORE}" condim="1" {CONTACT} rgba="0 0 0 0"/>'
        )
    g.append(
        f'<geom name="tube_bottom" type="box" size="0.001 {R_IN} {R_IN}" pos="{-BOTTOM - 0.001} 0 0" '
        f'contype="0" conaffinity="{BIT_BORE}" condim="1" {CONTACT} rgba="0 0 0 0"/>'
    )
    I_ax, I_tr = 0.012 * R_OUT**2, 0.012 * TUBE_LEN**2 / 12
    return (
        '<body name="tube" pos="-0.3 0.15 0.758"><freejoint name="tube"/>'
        f'<inertial pos="{-TUBE_LEN / 2} 0 0" mass="0.012" diaginertia="{I_ax:.3e} {I_tr:.3e} {I_tr:.3e}"/>'
        '<site name="tube_mouth" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def brush_xml() -> str:
    g = []
    for i in range(N_TIP):
        a = 2 * np.pi * i / N_TIP
        r = TIP_R - RHO
        g.append(
            f'<geom type="sphere" size="{RHO}" pos="{RHO} {r * np.cos(a):.6f} {r * np.sin(a):.6f}" '
            f'contype="{BIT_BORE}" conaffinity="0" condim="1" {CONTACT} rgba="0.7 0.7 0.7 1"/>'
        )
    g.append(
        f'<geom type="cylinder" size="{R_IN + 0.001} {HEAD_LEN / 2}" pos="{HEAD_LEN / 2 + 0.002} 0 0" '
        f'euler="0 1.5707963 0" contype="0" conaffinity="0" rgba="0.95 0.95 0.85 0.6"/>'
    )
    g.append(
        f'<geom type="cylinder" size="0.001 {(HANDLE[0] + 0.005) / 2}" pos="{(HANDLE[0] + 0.005) / 2} 0 0" '
        f'euler="0 1.5707963 0" contype="0" conaffinity="0" rgba="0.5 0.5 0.5 1"/>'
    )
    h = (HANDLE[1] - HANDLE[0] - 2 * HANDLE_R) / 2
    g.append(
        f'<geom name="brush_handle" type="capsule" size="{HANDLE_R} {h}" pos="{sum(HANDLE) / 2} 0 0" '
        f'euler="0 1.5707963 0" contype="{BIT_PAD}" conaffinity="0" '
        f'{CONTACT} rgba="0.2 0.4 0.8 1"/>'
    )
    m, com = 0.02, GRASP_BRUSH
    I_ax, I_tr = 0.5 * m * HANDLE_R**2, m * (HANDLE[1] ** 2) / 12
    return (
        '<body name="brush" pos="0.1 0.15 0.758"><freejoint name="brush"/>'
        f'<inertial pos="{com} 0 0" mass="{m}" diaginertia="{I_ax:.3e} {I_tr:.3e} {I_tr:.3e}"/>'
        '<site name="brush_tip" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


class TubeBrushing(ArmEnv):
    name = "tube_brushing"
    view_object, view_target = ("brush",), ("tube",)  # what its cameras must show (envs/cameras.py)
    work_area = (-0.08, 0.12, 0.14)  # between the two arms' tools
    platform = "dual_ur5e_pgi"
    instruction = "hold the test tube with the left arm and brush its inside with the right arm"
    operator_interface = "master"  # long bimanual sequence (Section III-D)

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = 0.00325
        max_decisions: int = 250
        variation_m: tuple = ((0.10, 0.10), (0.15, 0.10))  # left (tube), right (brush)
        grip_force: tuple = (40.0, 60.0)  # N per jaw: glass at the minimum, the brush handle
        start_drop_m: float = 0.15  # start TCPs this much below home, nearer the table

    def objects(self):
        return self.table_plane() + tube_xml() + brush_xml()

    def _ids(self, m):
        n = Names(m)
        self.tube_q, self.brush_q = n.qpos("tube"), n.qpos("brush")
        self.tube_b, self.brush_b = n.body("tube"), n.body("brush")
        self.mouth_site, self.tip_site = n.site("tube_mouth"), n.site("brush_tip")
        for s, f in zip(self.slots, self.grip_force):
            m.actuator_forcerange[s.ee_act] = (-f, f)
        self.table_z = self.scene_table_height()

    def start_tcp_offset(self):
        return np.tile([0.0, 0.0, -self.start_drop_m], (len(self.scene.arms), 1))

    def reset_task(self, rng, qpos, info):
        kt, kb = jax.random.split(rng)
        z = self.table_z
        half_l, half_r = (jnp.asarray(v) / 2 for v in self.variation_m)
        pt = jnp.asarray(TUBE_REGION) + jax.random.uniform(kt, (2,), minval=-half_l, maxval=half_l)
        pb = jnp.asarray(BRUSH_REGION) + jax.random.uniform(kb, (2,), minval=-half_r, maxval=half_r)
        unit = jnp.array([1.0, 0.0, 0.0, 0.0])
        qpos = qpos.at[self.tube_q : self.tube_q + 7].set(jnp.concatenate([jnp.array([pt[0], pt[1], z + R_OUT]), unit]))
        qpos = qpos.at[self.brush_q : self.brush_q + 7].set(
            jnp.concatenate([jnp.array([pb[0], pb[1], z + HANDLE_R]), unit])
        )
        info["strokes"] = jnp.zeros((), jnp.int32)
        info["armed"] = jnp.ones((), bool)
        info["tube_ref"] = jnp.zeros(3)
        info["tube_set"] = jnp.zeros((), bool)
        info["brush_set"] = jnp.zeros((), bool)
        info["slip"] = jnp.zeros(())
        info["dropped"] = jnp.zeros((), bool)
        info["phase"] = jnp.zeros((), jnp.int32)
        info["max_depth"] = -jnp.ones(())
        info["rim_hit"] = jnp.zeros((), bool)
        return qpos, info

    # -- geometry ---------------------------------------------------------------
    def geometry(self, d):
        sl, sr = self.slots
        tcp_l, R_l = self.tcp_world(d, sl)
        tcp_r, R_r = self.tcp_world(d, sr)
        mouth, Rt = d.site_xpos[self.mouth_site], d.xmat[self.tube_b]
        tip, Rb = d.site_xpos[self.tip_site], d.xmat[self.brush_b]
        off = Rt.T @ (tip - mouth)  # tip in the tube frame (x out of the mouth)
        return dict(
            tcp_l=tcp_l,
            R_l=R_l,
            tcp_r=tcp_r,
            R_r=R_r,
            mouth=mouth,
            Rt=Rt,
            tip=tip,
            Rb=Rb,
            rel_l=Rt.T @ (tcp_l - mouth),
            rel_r=Rb.T @ (tcp_r - tip),
            depth=-off[0],
            lateral=jnp.linalg.norm(off[1:]),
            off=off,
            closure_l=self.ee_state(d, sl)[0],
            closure_r=self.ee_state(d, sr)[0],
        )

    @staticmethod
    def _between_jaws(rel, lo, hi, closure):
        return (
            (closure > 0.7)
            & (closure < 0.97)
            & (jnp.abs(rel[1]) < 0.006)
            & (rel[2] > 0.005)
            & (rel[2] < 0.04)
            & (rel[0] > lo)
            & (rel[0] < hi)
        )

    def holding(self, g):
        tube = self._between_jaws(g["rel_l"], -TUBE_LEN + 0.01, -0.01, g["closure_l"])
        brush = self._between_jaws(g["rel_r"], HANDLE[0], HANDLE[1], g["closure_r"])
        return tube, brush

    def task_update(self, d, info):
        g = self.geometry(d)
        tube, brush = self.holding(g)
        info = dict(info)
        lifted_t = g["mouth"][2] > self.table_z + 0.03
        lifted_b = g["tip"][2] > self.table_z + 0.03
        first = tube & lifted_t & ~info["tube_set"]
        info["tube_ref"] = jnp.where(first, g["rel_l"], info["tube_ref"])
        info["tube_set"] = info["tube_set"] | first
        info["brush_set"] = info["brush_set"] | (brush & lifted_b)
        slip = jnp.where(info["tube_set"], jnp.linalg.norm(g["rel_l"] - info["tube_ref"]), 0.0)
        info["slip"] = jnp.maximum(info["slip"], slip)
        info["dropped"] = info["dropped"] | (info["tube_set"] & ~tube) | (info["brush_set"] & ~brush)
        inside = (g["depth"] > 0.003) & (g["lateral"] < R_IN)
        reached = inside & (g["depth"] >= DEEP) & info["armed"]
        info["strokes"] = info["strokes"] + reached.astype(jnp.int32)
        info["armed"] = jnp.where(reached, False, info["armed"] | (g["depth"] <= SHALLOW))
        info["phase"] = jnp.where(tube & brush, jnp.where(inside, 2, 1), 0)
        info["max_depth"] = jnp.maximum(info["max_depth"], jnp.where(brush, g["depth"], -1.0))
        on_rim = (
            (jnp.abs(g["depth"]) < 0.001)
            & (g["lateral"] > CLEARANCE + 0.0005)
            & (g["lateral"] < R_IN + 2 * WALL_HALF + TIP_R)
        )
        info["rim_hit"] = info["rim_hit"] | (brush & on_rim)
        return info

    def privileged(self, d, info):
        return jnp.concatenate(
            [
                d.qpos[self.tube_q : self.tube_q + 7],
                d.qpos[self.brush_q : self.brush_q + 7],
                jnp.stack([info["strokes"], info["armed"], info["phase"]]).astype(jnp.float32),
            ]
        )

    def offsets(self, d, info):
        """Each TCP relative to the part it picks (in the part's frame, as the grasp checks
        measure it), and the brush tip relative to the tube mouth (in the tube's frame)."""
        g = self.geometry(d)
        return [g["rel_l"], g["rel_r"], g["off"]]

    def success(self, d, info):
        g = self.geometry(d)
        tube, _ = self.holding(g)
        return (
            (info["strokes"] >= N_STROKES)
            & (g["depth"] >= DEEP)
            & (g["lateral"] <= self.tolerance_m)
            & tube
            & ~self.failed(d, info)
        )

    def failed(self, d, info):
        low = jnp.minimum(d.site_xpos[self.mouth_site][2], d.site_xpos[self.tip_site][2]) < self.table_z - 0.02
        return info["dropped"] | (info["slip"] > SLIP_FAIL) | low

    def task_metrics(self, d, info):
        g = self.geometry(d)
        return {
            "depth": g["depth"],
            "lateral": g["lateral"],
            "strokes": info["strokes"],
            "phase": info["phase"],
            "slip": info["slip"],
            "dropped": info["dropped"],
            "max_depth": info["max_depth"],
            "rim_hit": info["rim_hit"],
        }

    def hold_mouth(self):
        x, y, z = HOLD_MOUTH
        return jnp.array([x, y, self.table_z + z])

    def operator_view(self, d, info):
        """Critical: both objects in hand and the tip within 2 cm of the tube axis, from 4 cm in front
        of the mouth on (insertion and the strokes: a tip pressed against the bore is a coordination
        error too). Error: from the tip to the mouth (world); axis: the insertion direction.
        Progress: towards both grasps, then the tube to its hold pose and the tip to the mouth, then
        along the strokes."""
        g = self.geometry(d)
        held = info["phase"] >= 1
        axis = -g["Rt"][:, 0]
        grasp_t = g["mouth"] + g["Rt"] @ jnp.array([GRASP_TUBE, 0.0, GRASP_DZ])
        grasp_b = g["tip"] + g["Rb"] @ jnp.array([GRASP_BRUSH, 0.0, GRASP_DZ])
        tube, brush = self.holding(g)
        reach = -(
            jnp.where(tube, 0.0, jnp.linalg.norm(grasp_t - g["tcp_l"]))
            + jnp.where(brush, 0.0, jnp.linalg.norm(grasp_b - g["tcp_r"]))
        )
        standoff = g["mouth"] - axis * STANDOFF
        carry = 1.0 - jnp.linalg.norm(self.hold_mouth() - g["mouth"]) - jnp.linalg.norm(standoff - g["tip"])
        # travel along the strokes: each in-stroke and out-stroke is (DEEP - SHALLOW), the first in-stroke DEEP
        k, armed = info["strokes"], info["armed"].astype(jnp.int32)
        done_travel = jnp.where(k > 0, DEEP + (2 * k - 2 + armed) * (DEEP - SHALLOW), 0.0)
        leg = jnp.where(
            info["armed"], jnp.where(info["strokes"] > 0, DEEP - SHALLOW, DEEP) - (DEEP - g["depth"]), DEEP - g["depth"]
        )
        stroking = 2.0 + done_travel + jnp.clip(leg, 0.0, DEEP)
        progress = jnp.where(info["phase"] == 2, stroking, jnp.where(held, carry, reach))
        err = g["mouth"] - g["tip"]
        lateral = err - jnp.dot(err, axis) * axis
        critical = held & (jnp.linalg.norm(lateral) < 0.02) & (g["depth"] > -0.04)
        return {"critical": critical, "error": err, "progress": progress, "axis": axis}


# -- scripted expert ------------------------------------------------------------
def lateral_offset(state, magnitude, e1, e2):
    """A per-episode error of the given length in the plane of e1, e2, direction from the episode seed."""
    a = (state.info["episode_seed"].astype(jnp.float32) / 4294967296.0) * 2 * jnp.pi
    return magnitude * (jnp.cos(a) * e1 + jnp.sin(a) * e2)


DEFAULT_PARAMS = {"stroke_depth": DEEP + 0.008, "stroke_speed": 0.006}


PRESHAPE = 0.5  # jaws 40 mm apart on the way down: a short close on the 16 mm objects


def _pick(tcp, grasp_pt, g_cmd, closure, up):
    """Hover over the grasp point, descend, close; reopen after a miss. Returns (goal, grip, vmax)."""
    e_xy = jnp.linalg.norm((grasp_pt - tcp)[:2])
    hover = grasp_pt + 0.04 * up
    at_grasp = jnp.linalg.norm(grasp_pt - tcp) < 0.0015
    closing = g_cmd > 0.5
    missed = closing & (closure > 0.95)
    goal = jnp.where(
        e_xy > 0.002, jnp.where(tcp[2] < hover[2] - 0.01, jnp.array([tcp[0], tcp[1], hover[2]]), hover), grasp_pt
    )
    goal = jnp.where(closing & ~missed, tcp, goal)
    grip = jnp.where(missed, 0.0, jnp.where(at_grasp | closing, 1.0, PRESHAPE))
    vmax = jnp.where(e_xy > 0.002, 0.01, jnp.where(jnp.linalg.norm(grasp_pt - tcp) > 0.01, 0.006, 0.003))
    return goal, grip, vmax


def _arm_action(env, d, s, tcp, R, goal, vmax, grip, horizon, home):
    arm = env.arm_deltas(d, s, tcp, R, goal, vmax, horizon, R_home=home)
    return jnp.concatenate([arm, jnp.full((horizon, 1), grip)], -1)


def expert(env: TubeBrushing, params, state, rng, horizon: int = 10):
    """Left: grasp the tube, carry its mouth to the hold pose, keep it there. Right: grasp the brush,
    wait beside the hold pose, align the tip in front of the mouth plus the injected lateral error
    (perpendicular to the tube axis), insert slowly, then stroke between SHALLOW and ``stroke_depth``
    at ``stroke_speed`` until three strokes are counted."""
    d, info = state.data, state.info
    sl, sr = env.slots
    g = env.geometry(d)
    up = jnp.array([0.0, 0.0, 1.0])
    tube, brush = env.holding(g)
    Rt = g["Rt"]
    # left arm
    grasp_t = g["mouth"] + Rt @ jnp.array([GRASP_TUBE, 0.0, GRASP_DZ])
    goal_pick_l, grip_pick_l, v_pick_l = _pick(g["tcp_l"], grasp_t, info["arms"][0].g[0], g["closure_l"], up)
    hold = env.hold_mouth()
    lift_z = hold[2]
    e_hold = jnp.linalg.norm((hold - g["mouth"])[:2])
    mouth_goal = jnp.where(
        (e_hold > 0.01) & (g["mouth"][2] < lift_z - 0.01), jnp.array([g["mouth"][0], g["mouth"][1], lift_z]), hold
    )
    v_hold = jnp.where(jnp.linalg.norm(hold - g["mouth"]) > 0.01, 0.01, 0.002)
    goal_l = jnp.where(tube, g["tcp_l"] + mouth_goal - g["mouth"], goal_pick_l)
    v_l = jnp.where(tube, v_hold, v_pick_l)
    grip_l = jnp.where(tube, 1.0, grip_pick_l)
    # right arm
    grasp_b = g["tip"] + g["Rb"] @ jnp.array([GRASP_BRUSH, 0.0, GRASP_DZ])
    goal_pick_r, grip_pick_r, v_pick_r = _pick(g["tcp_r"], grasp_b, info["arms"][1].g[0], g["closure_r"], up)
    out = Rt[:, 0]  # out of the mouth
    err = lateral_offset(state, params["lateral_error_m"], Rt[:, 1], Rt[:, 2])
    line0 = g["mouth"] + err  # the insertion line: line0 - s * out, s = depth
    rel = g["tip"] - line0
    s_now = -jnp.dot(rel, out)  # tip depth along the line
    perp = rel + s_now * out
    en = jnp.linalg.norm(perp)
    at_hold = tube & (jnp.linalg.norm(hold - g["mouth"]) < 0.005)
    wait = hold + jnp.array([0.06, 0.0, 0.0])
    stroke_goal = jnp.where(info["armed"], params["stroke_depth"], SHALLOW - 0.008)
    front = s_now < -ENTRY  # in front of the mouth
    inside = s_now >= 0.005
    # in front: towards a point on the line just outside the mouth, correcting sideways on the way,
    # except close to the mouth and far off the line (back off to the standoff first)
    goal_front = jnp.where((en > 0.003) & (s_now > -STANDOFF), line0 + out * STANDOFF, line0 + out * 0.004)
    v_front = jnp.where(s_now < -STANDOFF - 0.005, 0.01, 0.004)
    # entry zone and inside: advance (or stroke) along the line once aligned, else sideways only
    aligned = en < jnp.where(inside, 0.0025, 0.0004)
    goal_in = jnp.where(aligned, line0 - out * stroke_goal, line0 - out * s_now)
    v_in = jnp.where(aligned, jnp.where(inside, params["stroke_speed"], 0.0015), 0.002)
    tip_goal = jnp.where(at_hold, jnp.where(front, goal_front, goal_in), wait)
    v_tip = jnp.where(at_hold, jnp.where(front, v_front, v_in), 0.01)
    goal_r = jnp.where(brush, g["tcp_r"] + tip_goal - g["tip"], goal_pick_r)
    v_r = jnp.where(brush, v_tip, v_pick_r)
    grip_r = jnp.where(brush, 1.0, grip_pick_r)
    a_l = _arm_action(env, d, sl, g["tcp_l"], g["R_l"], goal_l, v_l, grip_l, horizon, jnp.asarray(env._home_tcp[0][1]))
    a_r = _arm_action(env, d, sr, g["tcp_r"], g["R_r"], goal_r, v_r, grip_r, horizon, jnp.asarray(env._home_tcp[1][1]))
    return jnp.concatenate([a_l, a_r], -1)


ENV = TubeBrushing
