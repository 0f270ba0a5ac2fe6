"""2 mL vial transfer (FR3 + PGI-140-80): move two vials from one rack into diagonal slots of another.

Geometry (contact-rich, +-0.35 mm; Table II). A vial (11.6 mm across, 32 mm
tall, 6 g) is one body: a bottom edge of 16 spheres (radius 0.15 mm, outer
radius 5.8 mm) that stands on the table or the rack floor and meets the
socket walls, and a capsule body that the jaws grasp. The target rack
(400 g, free on the table) is a plate with a 2 x 2 grid of sockets at 24 mm
pitch; each of the two diagonal target sockets is a ring of 16 boxes, 10 mm
tall, whose faces are tangent to a circle 0.25 mm outside the vial, with a
flat rim and no lead-in; the plate is the socket floor. Allowing for both
polygons (and any yaw of the vial in its socket): a vial within 0.25 mm of
the socket axis goes in without touching, the radial play inside is
0.25-0.36 mm, and one 0.40-0.52 mm or more off (0.7 mm: twice the
tolerance) has bottom spheres standing on the flat rim.

Sequence: vial A goes to the socket at (-12, -12) mm of the rack, vial B to
(+12, +12) mm; B is picked after A is seated and released. Rack and source
positions and yaws are random over 40 x 40 cm (racks at least 12 cm apart),
placed where the FR3 reaches down with a vertical tool; the arm starts 20 cm
below and 10 cm in front of its home TCP, +-3 cm.

Failure modes (Section IV-A: "small deviations potentially causing jamming or
damage during insertion"; the multistep sequence):
- jamming on the rim. Physically the vial lands on the rim; but MuJoCo's
  soft friction lets a light vial pressed there creep through the jaws and
  tilt into the socket within a second or two, which a glass vial on a flat
  rim does not do. So the jam is declared by rule: a vial in hand whose
  bottom ring stands on its socket rim (a contact with a vertical normal at
  rim height) for 6 control steps in all (0.4 s) is jammed; the episode
  fails. Entering within tolerance never stands on the rim (edge contacts
  near the axis have slanted normals); the expert touches it 0-3 steps.
  Measured without the rule (JAM_STEPS = 10^6; 32 expert attempts at twice
  the tolerance, resets from key 0, 2026-12-21): 1 of 32 crept in, 28 stood
  on the rim until the time limit (44 control steps on it on average) and 3
  failed otherwise; with the rule 0 of 32 get in.
- damage: pressing a glass vial into its rack too hard breaks it. Rule: the
  vial in hand and off the table, the wrist force sensor reads more than
  15 N at the end of a control period: broken, the episode fails. The
  expert presses with about 4.5 N; pressing in steps of about 6 mm or more
  (some 18 N against a stop) breaks the vial.
- disturbing a placed vial: the jaws collide with both vials, so a careless
  second pick or carry can knock the first one over; a vial tilted more than
  30 degrees, or fallen off the table, or a tipped rack ends the episode.

Simplified: the source rack is drawn but does not collide (the vials stand
on the table inside it: extraction needs no precision); only the two target
sockets have walls (the off-diagonal ones are drawn; a vial aimed there lands
on the plate); each vial collides with its own socket only, so a swapped vial
passes through the other socket's walls; the jaws collide with the vials and
the rack plate, not with the socket walls; the vials do not collide with each
other. Breakage and jams are judged once per control period. MJX keeps the
160 nearest of about 600 contact candidates and runs 12 solver iterations
(with 6 it occasionally kicks a seated vial out when both sockets are busy).

Success: for both vials, bottom at least 8 mm below the rim of its socket,
lateral offset of the vial axis from the socket axis within 0.35 mm, vial
upright (within 30 degrees), nothing broken or jammed. Sparse reward.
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
from .experts import lateral_offset, yaw_offset
from .geometry import BIT_A, BIT_B, BIT_C, BIT_PAD, box_ring, heading, wrap, yaw_quat

VIAL_R = 0.0058
VIAL_H = 0.032
RHO = 0.00015
N_RING = 16
N_SOCKET = 16
CLEARANCE = 0.00025  # face clearance of the socket polygon
WALL_T = 0.0015  # socket wall half thickness
SOCKET_H = 0.010  # wall height above the floor
PLATE_H = 0.008  # rack plate thickness (its top is the socket floor)
PITCH = 0.024
RACK_HALF = 0.027
SLOTS = ((-PITCH / 2, -PITCH / 2), (PITCH / 2, PITCH / 2))  # vial A, vial B (rack frame)
OTHER_SLOTS = ((PITCH / 2, -PITCH / 2), (-PITCH / 2, PITCH / 2))
GRASP_Z = 0.040  # nominal TCP height above the vial bottom (jaw tips 15 mm above it)
OPEN = 1.0 - 0.018 / 0.080  # pre-grasp / release closure: 18 mm between the jaws
DEPTH_OK = 0.008
SEATED = SOCKET_H - 0.0005
LIFT = 0.035  # carry height of the vial bottom above the rim (clears a seated vial)
BREAK_N = 15.0
JAM_STEPS = 6  # control steps (0.4 s in all) standing on the rim in hand: jammed
UPRIGHT_COS = float(np.cos(np.deg2rad(30.0)))
CONTACT = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'
REGION_CENTER = (0.0, 0.18)  # the FR3 reaches down with its tool vertical from about 0.33 m
VIALS = ("vial_a", "vial_b")
BITS = (BIT_A, BIT_B)


def vial_xml(name: str, bit: int, rgba: str) -> str:
    g = []
    for i in range(N_RING):
        a = 2 * np.pi * (i + 0.5) / N_RING
        r = VIAL_R - RHO
        g.append(
            f'<geom type="sphere" size="{RHO}" pos="{r * np.cos(a):.6f} {r * np.sin(a):.6f} {RHO}" '
            f'contype="{bit}" conaffinity="0" {CONTACT} rgba="0.85 0.9 0.95 0.6"/>'
        )
    # grasped by the jaws (and what falls on the table if knocked over); the bottom cap stays 1 mm
    # above the ring so that only the ring carries the vial when it stands
    half = (VIAL_H - 2 * VIAL_R - 0.001) / 2
    g.append(
        f'<geom name="{name}_body" type="capsule" size="{VIAL_R} {half:.6f}" '
        f'pos="0 0 {VIAL_R + 0.001 + half:.6f}" contype="{BIT_PAD}" conaffinity="0" condim="4" '
        f'friction="1.2 0.01 0.0001" {CONTACT} rgba="0.85 0.9 0.95 0.5"/>'
    )
    g.append(
        f'<geom type="cylinder" size="{VIAL_R + 0.0002} 0.004" pos="0 0 {VIAL_H - 0.004}" contype="0" '
        f'conaffinity="0" rgba="{rgba}"/>'
    )
    m = 0.006
    ixx = m * (3 * VIAL_R**2 + VIAL_H**2) / 12
    return (
        f'<body name="{name}" pos="0 0 0.8"><freejoint name="{name}"/>'
        f'<inertial pos="0 0 {VIAL_H / 2}" mass="{m}" diaginertia="{ixx:.3e} {ixx:.3e} {m * VIAL_R**2 / 2:.3e}"/>'
        f'<site name="{name}_bottom" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def _ring(cx, cy, z0, height, affinity, rgba):
    """Socket wall: boxes with faces tangent to a circle CLEARANCE outside the vial."""
    return box_ring(
        N_SOCKET,
        VIAL_R + CLEARANCE,
        WALL_T,
        z0,
        height,
        f'contype="0" conaffinity="{affinity}" {CONTACT} rgba="{rgba}"',
        center=(cx, cy),
    )


def rack_xml(
    ring=_ring,
    half=RACK_HALF,
    socket_h=SOCKET_H,
    parts=VIALS,
    plate_rgba="0.2 0.45 0.7 1",
    wall_rgba="0.2 0.45 0.7 0.9",
) -> str:
    """The target rack: a plate (its top the socket floor) with the parts' two diagonal sockets,
    whose walls collide with their own part only, and the two drawn off-diagonal ones.
    ``ring(cx, cy, z0, height, affinity, rgba)`` builds one socket's wall."""
    h = half
    g = [
        f'<geom name="rack_plate" type="box" size="{h} {h} {PLATE_H / 2}" pos="0 0 {PLATE_H / 2}" '
        f'contype="{BIT_PAD | BIT_C}" conaffinity="{BIT_A | BIT_B}" {CONTACT} rgba="{plate_rgba}"/>'
    ]
    for (x, y), bit in zip(SLOTS, BITS):
        g += ring(x, y, PLATE_H, socket_h, bit, wall_rgba)
    for x, y in OTHER_SLOTS:
        g += ring(x, y, PLATE_H, socket_h, 0, wall_rgba)
    sites = "".join(
        f'<site name="slot_{v[-1]}_rim" pos="{x} {y} {PLATE_H + socket_h}" size="0.001"/>'
        for v, (x, y) in zip(parts, SLOTS)
    )
    m = 0.4
    I = float(f"{m * (2 * h) ** 2 / 6:.3e}")  # rounded first: MuJoCo checks A + B >= C as written
    return (
        f'<body name="rack" pos="0 0 0.75"><freejoint name="rack"/>'
        f'<inertial pos="0 0 {PLATE_H / 2}" mass="{m}" diaginertia="{I:.3e} {I:.3e} {2 * I:.3e}"/>'
        + sites
        + "".join(g)
        + "</body>\n"
    )


def source_rack_xml(ring=_ring, half=RACK_HALF, rgba="0.7 0.7 0.72 1") -> str:
    """Drawn only: the parts stand on the table inside it."""
    g = []
    for x, y in SLOTS + OTHER_SLOTS:
        g += ring(x, y, 0.0, 0.012, 0, rgba)
    h = half
    return (
        f'<body name="source_rack" mocap="true" pos="0 0 0.75">'
        f'<geom type="box" size="{h} {h} 0.0005" pos="0 0 0.0005" contype="0" conaffinity="0" '
        f'rgba="{rgba}"/>' + "".join(g) + "</body>\n"
    )


class VialTransfer(ArmEnv):
    name = "vial_transfer"
    view_object, view_target = ("vial_a", "vial_b"), ("rack",)  # what its cameras must show (envs/cameras.py)
    platform = "fr3_pgi"
    instruction = "transfer the two 2 mL vials into the diagonal slots of the other rack"
    # What a transfer of other parts between racks (cuvette_transfer) changes: the parts, the
    # socket depth, the grasp, hover and carry heights, the approach, the pre-grasp opening,
    # the breaking force, the racks' spacing, the parts' yaw at reset (uniform in part_yaw, plus
    # the source rack's when part_yaw_follows_rack) and the period of a part's footprint about z
    # (None: round, yaw does not matter).
    parts = VIALS
    socket_h = SOCKET_H
    depth_ok = DEPTH_OK
    seated_depth = SEATED
    lift = LIFT
    grasp_z = GRASP_Z
    hover = 0.03  # TCP over the grasp point while far from it: jaws clear a seated part
    approach_xy = 0.003  # lateral TCP error within which the open jaws go down over a part
    descend_v = 0.01  # speed down from the hover (m a control step; faster drifts sideways)
    open_closure = OPEN
    break_n = BREAK_N
    region_center = REGION_CENTER
    rack_gap = 0.12  # least distance between the racks' centres at reset, m
    part_yaw = (0.0, 2 * np.pi)
    part_yaw_follows_rack = False
    yaw_period = None

    @dataclasses.dataclass(frozen=True)
    class Config(ArmEnv.Config):
        tolerance_m: float = 0.00035
        max_decisions: int = 250
        # With the default 6 the solver occasionally fails to converge when both vials touch their
        # sockets at once and kicks the seated vial out.
        solver_iterations: int = 12
        max_contact_points: int | None = 160  # of about 600 candidates; at most about 130 within 0.5 mm
        grip_force: float = 40.0  # N per jaw (PGI-140-80 minimum setting: glass)

    def objects(self):
        return (
            self.table_plane()
            + rack_xml()
            + source_rack_xml()
            + vial_xml("vial_a", BIT_A, "0.15 0.3 0.8 1")
            + vial_xml("vial_b", BIT_B, "0.8 0.2 0.2 1")
        )

    def _ids(self, m):
        n = Names(m)
        self.vial_q = tuple(n.qpos(v) for v in self.parts)
        self.vial_b = np.array([n.body(v) for v in self.parts])
        self.bottom_site = np.array([n.site(v + "_bottom") for v in self.parts])
        self.rim_site = np.array([n.site(f"slot_{v[-1]}_rim") for v in self.parts])
        self.rack_q, self.rack_b = n.qpos("rack"), n.body("rack")
        self.source_mocap = n.mocap("source_rack")
        # contact roles: 1 + k the bottom ring of vial k, 3 + k the walls of its socket
        role = np.zeros(m.ngeom, np.int32)
        for k, bit in enumerate(BITS):
            role[(m.geom_bodyid == self.vial_b[k]) & (m.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE)] = 1 + k
            role[
                (m.geom_bodyid == self.rack_b)
                & (m.geom_type == mujoco.mjtGeom.mjGEOM_BOX)
                & (m.geom_conaffinity == bit)
            ] = 3 + k
        self.geom_role = role
        for s in self.slots:
            m.actuator_forcerange[s.ee_act] = (-self.grip_force, self.grip_force)
        self.table_z = self.scene_table_height()

    def reset_task(self, rng, qpos, info):
        kt, ks, ky1, ky2, kv = jax.random.split(rng, 5)
        c = jnp.asarray(self.region_center)
        half = jnp.asarray(self.variation_m) / 2
        pt = c + jax.random.uniform(kt, (2,), minval=-half, maxval=half)
        cand = c + jax.random.uniform(ks, (8, 2), minval=-half, maxval=half)
        ok = jnp.linalg.norm(cand - pt, axis=-1) > self.rack_gap
        ps = cand[jnp.argmax(ok)]
        z = self.table_z
        yt, ys = jax.random.uniform(ky1, (), maxval=2 * jnp.pi), jax.random.uniform(ky2, (), maxval=2 * jnp.pi)
        qpos = qpos.at[self.rack_q : self.rack_q + 7].set(jnp.concatenate([jnp.array([pt[0], pt[1], z]), yaw_quat(yt)]))
        cs, sn = jnp.cos(ys), jnp.sin(ys)
        Rs = jnp.array([[cs, -sn], [sn, cs]])
        yv = jax.random.uniform(kv, (2,), minval=self.part_yaw[0], maxval=self.part_yaw[1])
        if self.part_yaw_follows_rack:
            yv = yv + ys
        for i, q in enumerate(self.vial_q):
            p = ps + Rs @ jnp.asarray(SLOTS[i])
            qpos = qpos.at[q : q + 7].set(jnp.concatenate([jnp.array([p[0], p[1], z]), yaw_quat(yv[i])]))
        info["source"] = jnp.concatenate([ps, ys[None]])
        info["broken"] = jnp.zeros((), bool)
        info["rim_steps"] = jnp.zeros((), jnp.int32)
        info["jammed"] = jnp.zeros((), bool)
        info["current"] = jnp.zeros((), jnp.int32)
        info["phase"] = jnp.zeros((), jnp.int32)
        return qpos, info

    def start_tcp_offset(self):
        # start 20 cm lower and 10 cm further out than home: over the work region, not above it
        return np.array([[0.0, 0.10, -0.20]])

    def _finish(self, d, info, first=False):
        if first:  # the drawn source rack goes where this episode put the vials
            p = jnp.array([info["source"][0], info["source"][1], self.table_z])
            d = d.replace(
                mocap_pos=d.mocap_pos.at[self.source_mocap].set(p),
                mocap_quat=d.mocap_quat.at[self.source_mocap].set(yaw_quat(info["source"][2])),
            )
        return super()._finish(d, info, first)

    # -- geometry ---------------------------------------------------------------
    def geometry(self, d):
        s = self.slots[0]
        tcp, Rt = self.tcp_world(d, s)
        bottom = d.site_xpos[self.bottom_site]  # (2, 3)
        Rv = d.xmat[self.vial_b]  # (2, 3, 3)
        rim = d.site_xpos[self.rim_site]
        Rr = d.xmat[self.rack_b]
        rel = jnp.einsum("kji,kj->ki", Rv, tcp[None] - bottom)  # TCP in each vial's frame
        off = (bottom - rim) @ Rr  # vial bottom in the rack frame, from the rim
        closure = self.ee_state(d, s)[0]
        grasped = (
            (closure > 0.82) & (jnp.linalg.norm(rel[:, :2], axis=-1) < 0.003) & (rel[:, 2] > 0.025) & (rel[:, 2] < 0.06)
        )
        # yaw errors, wrapped to the footprint's period: each part from its socket (rack) and the
        # tool's from each part (the jaws squeeze along the tool's y axis, across two faces)
        if self.yaw_period is None:
            yaw = grasp_yaw = jnp.zeros(2)
        else:
            yaw = wrap(heading(Rv) - heading(Rr), self.yaw_period)
            grasp_yaw = wrap(heading(Rv) - heading(Rt), self.yaw_period)
        return dict(
            tcp=tcp,
            R=Rt,
            bottom=bottom,
            Rv=Rv,
            rim=rim,
            Rr=Rr,
            grasp_rel=rel,
            lateral=jnp.linalg.norm(off[:, :2], axis=-1),
            depth=-off[:, 2],
            closure=closure,
            grasped=grasped,
            upright=Rv[:, 2, 2],
            yaw=yaw,
            grasp_yaw=grasp_yaw,
        )

    def on_rim(self, d):
        """Per vial: its bottom ring stands on the top face of its socket wall (a contact at rim height
        whose normal is within 25 degrees of vertical; edge contacts of a vial entering the socket are
        slanted further)."""
        c = d._impl.contact  # MJX's contact list (JAX implementation)
        role = jnp.asarray(self.geom_role)
        r1, r2 = role[c.geom[:, 0]], role[c.geom[:, 1]]
        vertical = (jnp.abs(c.frame[:, 0, 2]) > 0.9) & (c.dist < 1e-4)
        rim_z = d.site_xpos[self.rim_site][:, 2]
        return jnp.stack(
            [
                jnp.any(
                    vertical
                    & (jnp.minimum(r1, r2) == 1 + k)
                    & (jnp.maximum(r1, r2) == 3 + k)
                    & (c.pos[:, 2] > rim_z[k] - 0.0005)
                )
                for k in range(2)
            ]
        )

    def task_update(self, d, info):
        g = self.geometry(d)
        info = dict(info)
        placed_a = (g["depth"][0] >= self.depth_ok) & (g["lateral"][0] < 0.002) & ~g["grasped"][0]
        k = placed_a.astype(jnp.int32)
        held = g["grasped"][k]
        s = self.slots[0]
        f = self.wrench(d, s)[0]
        lifted = g["bottom"][k, 2] > self.table_z + 0.002
        info["broken"] = info["broken"] | (held & lifted & (jnp.linalg.norm(f) > self.break_n))
        pressed = held & self.on_rim(d)[k]
        info["rim_steps"] = info["rim_steps"] + pressed.astype(jnp.int32)
        info["jammed"] = info["jammed"] | (info["rim_steps"] >= JAM_STEPS)
        near = jnp.linalg.norm((g["bottom"][k] - g["rim"][k])[:2]) < 0.003
        aligned = held & near & (g["depth"][k] > -0.01)
        info["current"] = k
        info["phase"] = 4 * k + jnp.where(held, jnp.where(aligned, jnp.where(g["depth"][k] > 0, 3, 2), 1), 0)
        return info

    def privileged(self, d, info):
        g = self.geometry(d)
        k = info["current"]
        poses = [d.qpos[q : q + 7] for q in self.vial_q] + [d.qpos[self.rack_q : self.rack_q + 7]]
        return jnp.concatenate(poses + [g["grasp_rel"][k, 2:3], jnp.stack([k, info["phase"]]).astype(jnp.float32)])

    def offsets(self, d, info):
        """TCP to the current vial's bottom, TCP to its socket rim, vial bottom to the rim."""
        g = self.geometry(d)
        k = info["current"]
        return [g["bottom"][k] - g["tcp"], g["rim"][k] - g["tcp"], g["rim"][k] - g["bottom"][k]]

    def _in_slot(self, g):
        ok = (g["depth"] >= self.depth_ok) & (g["lateral"] <= self.tolerance_m) & (g["upright"] > UPRIGHT_COS)
        return ok if self.tolerance_rad is None else ok & (jnp.abs(g["yaw"]) <= self.tolerance_rad)

    def success(self, d, info):
        return jnp.all(self._in_slot(self.geometry(d))) & ~info["broken"] & ~info["jammed"]

    def failed(self, d, info):
        g = self.geometry(d)
        tipped = jnp.any(g["upright"] < UPRIGHT_COS)
        off_table = jnp.any(g["bottom"][:, 2] < self.table_z - 0.02)
        rack_tipped = g["Rr"][2, 2] < 0.9
        return info["broken"] | info["jammed"] | tipped | off_table | rack_tipped

    def task_metrics(self, d, info):
        g = self.geometry(d)
        return {
            "depth_a": g["depth"][0],
            "depth_b": g["depth"][1],
            "lateral_a": g["lateral"][0],
            "lateral_b": g["lateral"][1],
            "placed": jnp.sum(self._in_slot(g)),
            "phase": info["phase"],
            "broken": info["broken"],
            "jammed": info["jammed"],
            "rim_steps": info["rim_steps"],
        }

    def operator_view(self, d, info):
        """Critical: the current vial in hand within 2 cm of its socket axis and not yet 2 mm in.
        Progress: 2 per placed vial, plus towards the grasp, then towards the seat."""
        g = self.geometry(d)
        k = info["current"]
        held = g["grasped"][k]
        err = g["rim"][k] - g["bottom"][k]
        grasp_pt = g["bottom"][k] + g["Rv"][k] @ jnp.array([0.0, 0.0, self.grasp_z])
        seat = g["rim"][k] - jnp.array([0.0, 0.0, self.socket_h])
        progress = 2.0 * k + jnp.where(
            held, 1.0 - jnp.linalg.norm(seat - g["bottom"][k]), -jnp.linalg.norm(grasp_pt - g["tcp"])
        )
        critical = held & (jnp.linalg.norm(err[:2]) < 0.02) & (g["depth"][k] < 0.002)
        return {"critical": critical, "error": err, "progress": progress, "yaw_error": g["yaw"][k]}


# -- scripted expert ------------------------------------------------------------
DEFAULT_PARAMS = {"grasp_z": GRASP_Z, "insert_step_m": 0.0015}


def expert(env: VialTransfer, params, state, rng, horizon: int = 10):
    """For part A, then part B: grasp at ``grasp_z`` (TCP above the part's bottom), lift, carry at a
    height that clears a seated part, align over the socket plus the injected lateral error,
    insert in steps of ``insert_step_m``, release once seated on the floor.

    Parts with a yaw period (square cuvettes) are also turned: the jaws across two faces before the
    grasp, then the part to its socket's yaw plus the injected ``yaw_error_rad`` before it goes in.
    Round vials keep the tool's home orientation."""
    d, info = state.data, state.info
    s = env.slots[0]
    g = env.geometry(d)
    k = info["current"]
    tcp = g["tcp"]
    bottom, Rv, rim, depth = g["bottom"][k], g["Rv"][k], g["rim"][k], g["depth"][k]
    grasped = g["grasped"][k]
    g_cmd = info["arms"][0].g[0]
    up = jnp.array([0.0, 0.0, 1.0])
    # yaw still to turn (0 for round parts): before the grasp the jaws to the faces, after it the part
    turn_free = g["grasp_yaw"][k]
    # (once 1 mm into the socket its walls set the yaw: no more turning)
    turn_held = (yaw_offset(state, params.get("yaw_error_rad", 0.0)) - g["yaw"][k]) * (g["depth"][k] < 0.001)
    # not grasped: rise clear, go over the part, descend, close
    grasp_pt = bottom + Rv @ up * params["grasp_z"]
    e_xy = jnp.linalg.norm((grasp_pt - tcp)[:2])
    hover = grasp_pt + env.hover * up
    at_grasp = (jnp.linalg.norm(grasp_pt - tcp) < 0.0015) & (jnp.abs(turn_free) < 0.01)
    closing = g_cmd > 0.9
    missed = closing & (g["closure"] > 0.95)
    far = e_xy > env.approach_xy  # within it the straight path down keeps the jaws off the part
    goal_free = jnp.where(
        far, jnp.where(tcp[2] < hover[2] - 0.01, jnp.array([tcp[0], tcp[1], hover[2]]), hover), grasp_pt
    )
    goal_free = jnp.where(closing & ~missed, tcp, goal_free)
    grip_free = jnp.where(missed, env.open_closure, jnp.where(at_grasp | closing, 1.0, env.open_closure))
    # grasped: lift, carry, align the part over its socket + error, insert, release when seated
    target = rim + lateral_offset(state, params["lateral_error_m"])
    e = (target - bottom)[:2]
    en = jnp.linalg.norm(e)
    lift_z = rim[2] + env.lift
    above = rim[2] + 0.003
    # align above the rim; an overshoot that lands on the rim is realigned there (no push down)
    aligning = ((en > 0.0001) | (jnp.abs(turn_held) > 0.002)) & (depth < 0.001)
    travel = (en > 0.003) | (jnp.abs(turn_held) > 0.02)  # carry height until over the socket and turned
    bottom_goal = jnp.where(
        travel,
        jnp.where(
            bottom[2] < lift_z - 0.005,
            jnp.array([bottom[0], bottom[1], lift_z]),
            jnp.array([target[0], target[1], lift_z]),
        ),
        jnp.where(
            aligning,
            jnp.array([target[0], target[1], jnp.minimum(bottom[2], above)]),
            jnp.array([target[0], target[1], rim[2] - env.socket_h - 0.002]),
        ),
    )
    seated = (depth >= env.seated_depth) & (g["lateral"][k] < 0.002)
    goal_held = jnp.where(seated, tcp, tcp + (bottom_goal - bottom))
    v_held = jnp.where(
        travel, 0.01, jnp.where(aligning, jnp.where(bottom[2] > above + 0.01, 0.006, 0.0015), params["insert_step_m"])
    )
    vmax = jnp.where(
        grasped, v_held, jnp.where(far, 0.01, jnp.where(tcp[2] > grasp_pt[2] + 0.02, env.descend_v, 0.004))
    )
    goal = jnp.where(grasped, goal_held, goal_free)
    grip = jnp.where(grasped, jnp.where(seated, env.open_closure, 1.0), grip_free)
    R_goal = None  # round parts: the tool's home orientation
    if env.yaw_period is not None:
        R_home = jnp.asarray(env._home_tcp[0][1])
        turn = jnp.where(grasped, jnp.where(seated, 0.0, turn_held), turn_free)
        yaw_now = heading(g["R"]) - heading(R_home)
        R_goal = so3.exp(jnp.array([0.0, 0.0, 1.0]) * (yaw_now + turn)) @ R_home
    arm = env.arm_deltas(d, s, tcp, g["R"], goal, vmax, horizon, R_home=R_goal)
    return jnp.concatenate([arm, jnp.full((horizon, 1), grip)], -1)


ENV = VialTransfer
