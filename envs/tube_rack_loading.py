"""Tube rack loading (FR3 + PGI-140-80): lift a centrifuge-tube rack and insert it into a loading slot
(Section IV-A; Table II: +-0.25 mm and +-0.3 degrees about z, 40 x 40 cm, 150 decisions).

Geometry. The rack (80 g with its eight 1.5 mL tubes) is an 80 x 24 x 40 mm block: a bottom edge of
22 spheres (radius 0.05 mm; corners and every 10 mm along the sides) that stands on the table or the
slot's floor and meets the slot's walls, and vertical capsules along its long faces that the jaws
grasp (at its middle, across its 24 mm width) and that carry it if it falls over. The loader is a
fixture on the table (placed at reset): a base whose top is the slot's floor and a rectangular
pocket of four walls, 12 mm tall, standing 0.25 mm outside the rack's faces (the lateral
tolerance), with a flat rim and no lead-in. The rack's half length h = 40 mm turns the angular
tolerance into a lateral one at its ends: turned by theta and shifted by e across the slot, its
corners reach 12 cos(theta) + 40 sin(theta) + e mm from the axis, so it goes in while
e + 40 sin(theta) < 0.25 mm: square to the slot up to 0.25 mm off its axis, on the axis turned by
up to 0.36 degrees. At 0.5x the tolerance on both axes (0.125 mm, 0.15 degrees) the corners clear
the walls by 0.02 mm; just beyond it on either axis alone (1.1x: 0.275 mm; 1.4x: 0.42 degrees,
0.29 mm at the ends) the edge meets the rim's corner, and from 1.2x (1.6x of the angle) it stands
on the flat rim. One rectangular fit cannot match both tolerances at once
(a 0.25 mm play admits 0.36 degrees, a 0.3 degree fit would admit only 0.21 mm): turns between
0.30 and 0.36 degrees go in and are failed by the success predicate alone. A seated rack keeps
that play.

Sequence: the expert turns the jaws square to the rack's long faces, grasps it at its middle,
lifts, carries it over the slot while turning it to the slot's yaw (plus any injected yaw error),
aligns and lowers it in, and lets go. The rack lies on the table anywhere in the 40 x 40 cm region, turned
within +-45 degrees of the tool's home heading; the loader at least 15 cm from it, turned within
+-30 degrees of it; the arm starts as vial_transfer's does.

Failure modes (Section IV-A: "a jammed or tilted rack fails"; precise force control):
- jam: the rack in hand pressed on the rim (a contact with a vertical normal at rim height between
  its edge and the walls) for 6 control steps in all (0.4 s): the episode fails. The geometry, not
  the rule, keeps a misaligned rack out; the rule ends, at 0.4 s, an episode that would otherwise
  stand on the rim until the time limit. Measured without it (JAM_STEPS = 10^6; 32 expert attempts
  at twice both tolerances, resets from key 0, 2026-12-21): 0 of 32 got in, 20 stood on the rim
  until the time limit (69 control steps on it on average), 11 tilted over and 1 was damaged;
- damage: more than 30 N on the wrist with the rack in hand and within 3 mm of the slot's floor
  (forcing a misaligned rack, or ramming it home): the episode fails;
- tilt: the rack tilted more than 10 degrees (dropped, knocked over, levered on a wall) or off
  the table: the episode fails.

Simplified: the loader is a fixed (mocap) fixture; only the rack's bottom edge collides with the
slot's walls and floor, its capsules with the jaws and the table; the tubes are drawn only.

Success: the rack let go with its bottom at least 10 mm below the rim (seated: 12 mm), its centre
within 0.25 mm of the slot's axis, its yaw within 0.3 degrees of the slot's (modulo 180 degrees),
tilted less than 1 degree, not jammed or damaged. Sparse reward.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from robots import so3
from robots.sim import Names

from .arm_env import ArmEnv
from .experts import insert, lateral_offset, pick, ramp, yaw_offset
from .geometry import BIT_A, BIT_PAD, heading, wrap, yaw_quat
from .operator import Keyboard

HALF = (0.040, 0.012, 0.020)  # rack half sizes: length, width, height
RHO = 0.00005
CAP_R = 0.0015  # grasp capsules
CLEARANCE = 0.00025
WALL_T, WALL_H = 0.0015, 0.012
BASE_H = 0.010  # loader base: its top is the slot's floor
DEPTH_OK = 0.010
SEATED = WALL_H - 0.0005
GRASP_Z = 0.045  # TCP above the rack's bottom (jaw tips 20 mm above it, 8 mm over the rim seated)
LIFT = 0.02  # carried bottom over the rim
JAM_STEPS, DAMAGE_N = 6, 30.0
UPRIGHT_OK = float(np.cos(np.deg2rad(1.0)))
UPRIGHT_FAIL = float(np.cos(np.deg2rad(10.0)))
REGION_CENTER = (0.0, 0.18)
RACK_YAW, LOADER_YAW = np.deg2rad(45.0), np.deg2rad(30.0)
CONTACT = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'


def rack_xml() -> str:
    hx, hy, hz = HALF
    g = []
    rx, ry = hx - RHO, hy - RHO
    pts = {(round(x, 9), round(s * ry, 9)) for x in np.linspace(-rx, rx, 9) for s in (-1, 1)}
    pts |= {(round(s * rx, 9), round(y, 9)) for y in np.linspace(-ry, ry, 4) for s in (-1, 1)}
    for x, y in sorted(pts):
        g.append(
            f'<geom type="sphere" size="{RHO}" pos="{x:.6f} {y:.6f} {RHO}" contype="{BIT_A}" conaffinity="0" '
            f'{CONTACT} rgba="0.55 0.75 0.9 1"/>'
        )
    half_len = (2 * hz - 0.001 - 2 * CAP_R) / 2
    for x in (-(hx - CAP_R), -0.006, 0.006, hx - CAP_R):
        for s in (-1, 1):
            g.append(
                f'<geom type="capsule" size="{CAP_R} {half_len:.6f}" pos="{x:.6f} {s * (hy - CAP_R):.6f} '
                f'{0.001 + CAP_R + half_len:.6f}" contype="{BIT_PAD}" conaffinity="0" condim="4" '
                f'friction="1.2 0.01 0.0001" {CONTACT} rgba="0 0 0 0"/>'
            )
    vis = 'contype="0" conaffinity="0"'
    g.append(f'<geom type="box" size="{hx} {hy} {hz - 0.0005}" pos="0 0 {hz + 0.0005}" {vis} rgba="0.55 0.75 0.9 1"/>')
    for x in (-0.028, -0.016, 0.016, 0.028):  # the tubes (the middle left free for the jaws)
        for y, cap in ((-0.006, "0.95 0.8 0.2 1"), (0.006, "0.3 0.75 0.35 1")):
            g.append(
                f'<geom type="cylinder" size="0.0045 0.010" pos="{x} {y} {2 * hz + 0.010}" {vis} '
                f'rgba="0.92 0.92 0.9 0.7"/>'
            )
            g.append(f'<geom type="cylinder" size="0.0052 0.002" pos="{x} {y} {2 * hz + 0.021}" {vis} rgba="{cap}"/>')
    m = 0.08
    I = [m * (b**2 + c**2) / 3 for b, c in ((hy, hz), (hx, hz), (hx, hy))]
    return (
        '<body name="rack" pos="0 0 0.8"><freejoint name="rack"/>'
        f'<inertial pos="0 0 {hz}" mass="{m}" diaginertia="{I[0]:.3e} {I[1]:.3e} {I[2]:.3e}"/>'
        '<site name="rack_bottom" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def loader_xml() -> str:
    hx, hy, _ = HALF
    ix, iy = hx + CLEARANCE, hy + CLEARANCE  # the pocket's inner half sizes
    ox, oy = ix + 2 * WALL_T, iy + 2 * WALL_T
    walls = f'contype="0" conaffinity="{BIT_A}" {CONTACT} rgba="0.35 0.38 0.42 1"'
    z = BASE_H + WALL_H / 2
    g = [
        f'<geom type="box" size="{ox + 0.015} {oy + 0.012} {BASE_H / 2}" pos="0 0 {BASE_H / 2}" {walls}/>',
        f'<geom type="box" size="{ox} {WALL_T} {WALL_H / 2}" pos="0 {iy + WALL_T} {z}" {walls}/>',
        f'<geom type="box" size="{ox} {WALL_T} {WALL_H / 2}" pos="0 {-(iy + WALL_T)} {z}" {walls}/>',
        f'<geom type="box" size="{WALL_T} {iy} {WALL_H / 2}" pos="{ix + WALL_T} 0 {z}" {walls}/>',
        f'<geom type="box" size="{WALL_T} {iy} {WALL_H / 2}" pos="{-(ix + WALL_T)} 0 {z}" {walls}/>',
    ]
    return (
        '<body name="loader" mocap="true" pos="0 0.3 0.75">'
        f'<site name="slot_rim" pos="0 0 {BASE_H + WALL_H}" size="0.001"/>' + "".join(g) + "</body>\n"
    )


class TubeRackLoading(ArmEnv):
    name = "tube_rack_loading"
    view_object, view_target = ("rack",), ("loader",)  # what its cameras must show (envs/cameras.py)
    platform = "fr3_pgi"
    instruction = "load the tube rack into the slot"

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = 0.00025
        tolerance_rad: float = float(np.deg2rad(0.3))
        max_decisions: int = 150
        solver_iterations: int = 12
        max_contact_points: int | None = 200  # seated: 22 floor, up to 22 wall and the jaws
        grip_force: float = 60.0  # N per jaw: a loaded polypropylene rack

    # The operator's coarse key steps: 1.5 mm (the default 4 mm a step drops the rack into the slot
    # at 60 mm/s, where it tilts and jams) and 0.02 rad: at the default ROT_STEP (0.013) the
    # keyboard rescue of a rack turned 2x the tolerance stalled over the slot until the time limit
    # (tests/test_envs_tube_rack.py; 65 decisions with 0.02). In Stage II the actor clips every
    # operator command to the demonstrations' per-step range (stream.task_io.task_env).
    operator_keyboard = Keyboard(coarse_m=0.0015, coarse_rad=0.02)

    def objects(self):
        return self.table_plane() + loader_xml() + rack_xml()

    def _ids(self, m):
        n = Names(m)
        self.rack_q, self.rack_b = n.qpos("rack"), n.body("rack")
        self.bottom_site, self.rim_site = n.site("rack_bottom"), n.site("slot_rim")
        self.loader_mocap, self.loader_b = n.mocap("loader"), n.body("loader")
        # contact roles: 1 the rack's bottom edge, 2 the slot's walls (not its floor)
        role = np.zeros(m.ngeom, np.int32)
        role[(m.geom_bodyid == self.rack_b) & (m.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE)] = 1
        walls = np.flatnonzero(m.geom_bodyid == self.loader_b)[1:]
        role[walls] = 2
        self.geom_role = role
        for s in self.slots:
            m.actuator_forcerange[s.ee_act] = (-self.grip_force, self.grip_force)
        self.table_z = self.scene_table_height()

    @property
    def home_heading(self) -> float:
        """The heading of the tool's x axis at home (45 degrees on the FR3)."""
        R = np.asarray(self._home_tcp[0][1])
        return float(np.arctan2(R[1, 0], R[0, 0]))

    def reset_task(self, rng, qpos, info):
        kr, kl, ky1, ky2 = jax.random.split(rng, 4)
        c = jnp.asarray(REGION_CENTER)
        half = jnp.asarray(self.variation_m) / 2
        pr = c + jax.random.uniform(kr, (2,), minval=-half, maxval=half)
        cand = c + jax.random.uniform(kl, (16, 2), minval=-half, maxval=half)
        pl = cand[jnp.argmax(jnp.linalg.norm(cand - pr, axis=-1) > 0.15)]
        z = self.table_z
        # yaws about the tool's home heading: the jaws turn at most 45 degrees to grasp, 75 to load
        yr = self.home_heading + jax.random.uniform(ky1, (), minval=-RACK_YAW, maxval=RACK_YAW)
        yl = self.home_heading + jax.random.uniform(ky2, (), minval=-LOADER_YAW, maxval=LOADER_YAW)
        qpos = qpos.at[self.rack_q : self.rack_q + 7].set(jnp.concatenate([jnp.array([pr[0], pr[1], z]), yaw_quat(yr)]))
        info["loader_pose"] = jnp.concatenate([jnp.array([pl[0], pl[1], z]), yaw_quat(yl)])
        info.update(
            rim_steps=jnp.zeros((), jnp.int32),
            jammed=jnp.zeros((), bool),
            damaged=jnp.zeros((), bool),
            phase=jnp.zeros((), jnp.int32),
        )
        return qpos, info

    def start_tcp_offset(self):
        return np.array([[0.0, 0.10, -0.20]])

    def place_mocap(self, d, info):
        p = info["loader_pose"]
        return d.replace(
            mocap_pos=d.mocap_pos.at[self.loader_mocap].set(p[:3]),
            mocap_quat=d.mocap_quat.at[self.loader_mocap].set(p[3:]),
        )

    # -- geometry ---------------------------------------------------------------
    def geometry(self, d):
        s = self.slots[0]
        tcp, Rt = self.tcp_world(d, s)
        bottom, Rk = d.site_xpos[self.bottom_site], d.xmat[self.rack_b]
        rim, Rl = d.site_xpos[self.rim_site], d.site_xmat[self.rim_site].reshape(3, 3)
        rel = Rk.T @ (tcp - bottom)
        off = Rl.T @ (bottom - rim)
        return dict(
            tcp=tcp,
            R=Rt,
            bottom=bottom,
            Rk=Rk,
            rim=rim,
            Rl=Rl,
            grasp_rel=rel,
            lateral=jnp.linalg.norm(off[:2]),
            depth=-off[2],
            closure=self.ee_state(d, s)[0],
            yaw=wrap(heading(Rk) - heading(Rl), np.pi),
            grasp_yaw=wrap(heading(Rk) - heading(Rt), np.pi),
            upright=Rk[2, 2],
        )

    def _grasped(self, g):
        return (
            (g["closure"] > 0.65)
            & (jnp.linalg.norm(g["grasp_rel"][:2]) < 0.004)
            & (g["grasp_rel"][2] > 0.03)
            & (g["grasp_rel"][2] < 0.06)
        )

    def on_rim(self, d):
        c = d._impl.contact
        role = jnp.asarray(self.geom_role)
        r1, r2 = role[c.geom[:, 0]], role[c.geom[:, 1]]
        vertical = (jnp.abs(c.frame[:, 0, 2]) > 0.9) & (c.dist < 1e-4)
        rim_z = d.site_xpos[self.rim_site][2]
        return jnp.any(
            vertical & (jnp.minimum(r1, r2) == 1) & (jnp.maximum(r1, r2) == 2) & (c.pos[:, 2] > rim_z - 0.0005)
        )

    def task_update(self, d, info):
        g = self.geometry(d)
        held = self._grasped(g)
        f = jnp.linalg.norm(self.wrench(d, self.slots[0])[0])
        info = dict(info)
        info["rim_steps"] = info["rim_steps"] + (held & self.on_rim(d)).astype(jnp.int32)
        info["jammed"] = info["jammed"] | (info["rim_steps"] >= JAM_STEPS)
        low = (g["lateral"] < 0.01) & (g["depth"] > WALL_H - 0.003)
        info["damaged"] = info["damaged"] | (held & low & (f > DAMAGE_N))
        aligned = held & (jnp.linalg.norm((g["bottom"] - g["rim"])[:2]) < 0.005) & (g["depth"] > -0.01)
        info["phase"] = jnp.where(held, jnp.where(aligned, jnp.where(g["depth"] > 0, 3, 2), 1), 0)
        return info

    def privileged(self, d, info):
        """Rack pose, loader pose, grasp height, phase and rim count, then the yaw still to turn (the
        rack's from the slot and the jaws' from the rack; rad, and squashed at 0.3 degrees)."""
        g = self.geometry(d)
        yaw = jnp.stack([g["yaw"], g["grasp_yaw"]])
        return jnp.concatenate(
            [
                d.qpos[self.rack_q : self.rack_q + 7],
                info["loader_pose"],
                g["grasp_rel"][2:3],
                jnp.stack([info["phase"], info["rim_steps"]]).astype(jnp.float32),
                yaw,
                jnp.tanh(yaw / self.tolerance_rad),
            ]
        )

    def offsets(self, d, info):
        """TCP to the nominal grasp point, TCP to the slot's rim centre, rack bottom to the rim centre."""
        g = self.geometry(d)
        grasp_pt = g["bottom"] + g["Rk"] @ jnp.array([0.0, 0.0, GRASP_Z])
        return [grasp_pt - g["tcp"], g["rim"] - g["tcp"], g["rim"] - g["bottom"]]

    def success(self, d, info):
        g = self.geometry(d)
        return (
            (g["depth"] >= DEPTH_OK)
            & (g["lateral"] <= self.tolerance_m)
            & (jnp.abs(g["yaw"]) <= self.tolerance_rad)
            & (g["upright"] > UPRIGHT_OK)
            & ~self._grasped(g)
            & ~info["jammed"]
            & ~info["damaged"]
        )

    def failed(self, d, info):
        g = self.geometry(d)
        return info["jammed"] | info["damaged"] | (g["upright"] < UPRIGHT_FAIL) | (g["bottom"][2] < self.table_z - 0.02)

    def task_metrics(self, d, info):
        g = self.geometry(d)
        return {
            "depth": g["depth"],
            "lateral": g["lateral"],
            "yaw": g["yaw"],
            "upright": g["upright"],
            "phase": info["phase"],
            "rim_steps": info["rim_steps"],
            "jammed": info["jammed"],
            "damaged": info["damaged"],
        }

    def operator_view(self, d, info):
        """Critical: the rack in hand within 2 cm of the slot's axis, not yet 2 mm in. Progress:
        towards the grasp, then towards the seat."""
        g = self.geometry(d)
        held = info["phase"] >= 1
        err = g["rim"] - g["bottom"]
        grasp_pt = g["bottom"] + g["Rk"] @ jnp.array([0.0, 0.0, GRASP_Z])
        seat = g["rim"] - jnp.array([0.0, 0.0, WALL_H])
        progress = jnp.where(held, 1.0 - jnp.linalg.norm(seat - g["bottom"]), -jnp.linalg.norm(grasp_pt - g["tcp"]))
        critical = held & (jnp.linalg.norm(err[:2]) < 0.02) & (g["depth"] < 0.002)
        return {"critical": critical, "error": err, "progress": progress, "yaw_error": g["yaw"]}


# -- scripted expert ------------------------------------------------------------
DEFAULT_PARAMS = {"grasp_z": GRASP_Z, "yaw_error_rad": 0.0, "set_down_speed": 0.3, "press_m": 0.002}


def expert(env: TubeRackLoading, params, state, rng, horizon: int = 10):
    """Turn the jaws square to the rack, grasp it at ``grasp_z`` above its bottom, carry it over the
    slot turning it to the slot's yaw plus the injected yaw error, align it plus the injected lateral
    error, lower it towards ``press_m`` below the floor (the last 5 mm at ``set_down_speed`` times the
    stopper's insertion speed), centre and square it in the slot's play and let go: the
    stopper expert's ``pick`` and ``insert``, with each turn still to make counted as lateral error
    at the rack's ends (the turn times its half length)."""
    d = state.data
    s = env.slots[0]
    g = env.geometry(d)
    tcp, bottom = g["tcp"], g["bottom"]
    held = state.info["phase"] >= 1
    turn_free = g["grasp_yaw"]
    turn_held = (yaw_offset(state, params["yaw_error_rad"]) - g["yaw"]) * (g["depth"] < 0.001)
    goal_free, grip_free, v_free = pick(
        env, state, tcp, bottom, g["Rk"], params["grasp_z"], extra_error=HALF[0] * jnp.abs(turn_free)
    )
    part_goal, v_held, _ = insert(
        state,
        bottom,
        g["rim"],
        g["depth"],
        g["lateral"],
        params["lateral_error_m"],
        sink=WALL_H + params["press_m"],
        lift=LIFT,
        extra_error=HALF[0] * jnp.abs(turn_held),
    )
    in_slot = (g["depth"] >= SEATED) & (g["lateral"] < 0.002)
    # seated: centre and square it in the slot's play (landing can push it up to the play aside or
    # turn it as far), then hold still and let go (rising while the pads still touch would drag it)
    aim = (g["rim"] + lateral_offset(state, params["lateral_error_m"]) - bottom).at[2].set(0.0)
    square = yaw_offset(state, params["yaw_error_rad"]) - g["yaw"]
    centred = (jnp.linalg.norm(aim) < 0.0001) & (jnp.abs(square) < 0.0005)
    goal = jnp.where(in_slot, tcp + aim * (held & ~centred), jnp.where(held, tcp + (part_goal - bottom), goal_free))
    release = in_slot & (centred | ~held)
    # set it down gently: ``set_down_speed`` times the insertion speed over the last 5 mm to the floor
    v_held = v_held * (1.0 + (params["set_down_speed"] - 1.0) * ramp(g["depth"], WALL_H - 0.008, WALL_H - 0.005))
    v_held = jnp.where(in_slot, 0.0003, v_held)
    vmax = jnp.where(held, v_held, v_free)
    grip = jnp.where(release, 0.0, jnp.where(held, 1.0, grip_free))
    R_home = jnp.asarray(env._home_tcp[0][1])
    turn = jnp.where(held, jnp.where(in_slot, square, turn_held), turn_free)
    R_goal = so3.exp(jnp.array([0.0, 0.0, 1.0]) * (heading(g["R"]) - heading(R_home) + turn)) @ R_home
    arm = env.arm_deltas(d, s, tcp, g["R"], goal, vmax, horizon, R_home=R_goal)
    return jnp.concatenate([arm, jnp.full((horizon, 1), grip)], -1)


ENV = TubeRackLoading
