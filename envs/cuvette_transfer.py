"""Cuvette transfer (FR3 + PGI-140-80): move two square glass cuvettes from one rack into two
diagonal slots of another (Section IV-A; Table II: +-0.3 mm and +-2 degrees about z, 25 x 25 cm).

The sequence, the racks, the jam and breakage rules and the scripted expert are vial_transfer's
(this task subclasses it); what differs is the part's square footprint, which makes its yaw
matter, and the glass.

Geometry. A cuvette is a standard 12.5 x 12.5 x 45 mm cell of 10 g: a bottom edge of 16 spheres
(radius 0.05 mm; four corners and three more along each side) that stands on the table or the
socket floor and meets the socket walls, and four vertical capsules (radius 1.5 mm) along its
corners that the jaws grasp. Each target socket is a square of four boxes, 12 mm tall, whose
faces stand 0.3 mm (the lateral tolerance) outside the cuvette's faces, with a flat rim and no
lead-in. With the cuvette's half width a = 6.25 mm, a cuvette turned by theta and shifted by e
along a face normal reaches a (cos theta + sin theta) + e: square to the socket it goes in up to
0.3 mm off the axis, and on the axis turned by up to 2.8 degrees; at 0.5x the tolerance on both
(0.15 mm and 1 degree) it clears the wall by 0.04 mm; just beyond the lateral tolerance (1.1x)
its edge meets the rim's corner, and at 1.2x (or 1.8x of the angle: 3.6 degrees) it stands on
the flat rim. A square cell of this size cannot match both tolerances with one fit (a 2 degree
fit would admit only 0.21 mm): turns between 2 and 2.8 degrees go in and are failed by the success
predicate alone. A seated cuvette keeps that play.

Sequence (vial_transfer's): cuvette A to the socket at (-12, -12) mm of the rack, cuvette B to
(+12, +12) mm. The expert turns the jaws square to the cuvette's faces before it grasps, and
the cuvette square to its socket (plus any injected yaw error) before it goes in. The source
rack's yaw is random, and each cuvette stands within +-2 degrees of it; the target rack's yaw
is random; both racks lie in the 25 x 25 cm region, at least 9 cm apart.

Failure modes (fragile glass): a cuvette pressed on the rim for 6 control steps is jammed, more
than 15 N on the wrist with the cuvette in hand and off the table breaks it, and a cuvette
tilted more than 30 degrees or off the table, or a tipped rack, ends the episode. The jam rule
(vial_transfer's JAM_STEPS) models the damage; the square socket keeps a misaligned cuvette out:
without the rule (JAM_STEPS = 10^6; 32 expert attempts at twice both tolerances, resets from
key 0, 2026-12-21) 0 of 32 got in, 24 stood on the rim until the time limit (86 control steps on
it on average) and 8 tipped over.

Materials: the cuvettes are clear glass (low alpha) with frosted grip faces, a coloured liquid
(A blue, B red) and a dark rim; the racks are clear acrylic with visible edges. As for the
vials, the source rack is drawn and does not collide, each cuvette collides only with its own
socket, the jaws do not collide with socket walls, and the cuvettes not with each other.

Success: for both cuvettes, bottom at least 10 mm below the rim of its socket, lateral offset
of its axis from the socket axis within 0.3 mm, yaw within 2 degrees of the socket's (modulo
90 degrees), upright, nothing broken or jammed. Sparse reward.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .geometry import BIT_A, BIT_B, BIT_PAD, box_ring
from .vial_transfer import CONTACT, PITCH, VialTransfer, expert, rack_xml, source_rack_xml

HALF = 0.00625  # the cuvette's half width
HEIGHT = 0.045
RHO = 0.00005  # the edge spheres: small, so that a corner turned 4 degrees lands on the rim
CORNER_R = 0.0015  # the grasped corner capsules
CLEARANCE = 0.0003  # socket face clearance: the lateral tolerance
WALL_T = 0.0015
SOCKET_H = 0.012
DEPTH_OK = 0.010
GRASP_Z = 0.042  # TCP above the cuvette's bottom (jaw tips 17 mm above it, 5 mm over the rim when seated)
OPEN = 1.0 - 0.022 / 0.080  # 22 mm between the jaws: clears the cuvette's diagonal (17.7 mm) at any yaw
RACK_HALF = PITCH / 2 + HALF + CLEARANCE + 2 * WALL_T + 0.002
CUVETTES = ("cuvette_a", "cuvette_b")
GLASS = "0.85 0.93 0.98 0.22"


def cuvette_xml(name: str, bit: int, liquid_rgba: str) -> str:
    g = []
    r = HALF - RHO
    ts = np.linspace(-r, r, 4)
    pts = {(round(x, 9), round(y, 9)) for t in ts for x, y in ((t, -r), (t, r), (-r, t), (r, t))}
    for x, y in sorted(pts):
        g.append(
            f'<geom type="sphere" size="{RHO}" pos="{x:.6f} {y:.6f} {RHO}" contype="{bit}" conaffinity="0" '
            f'{CONTACT} rgba="{GLASS}"/>'
        )
    # grasped by the jaws (and what lands on the table if knocked over); they stop 1 mm above the
    # bottom so that only the edge spheres carry a standing cuvette
    c = HALF - CORNER_R
    half_len = (HEIGHT - 0.001 - 2 * CORNER_R) / 2
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        g.append(
            f'<geom type="capsule" size="{CORNER_R} {half_len:.6f}" pos="{sx * c:.6f} {sy * c:.6f} '
            f'{0.001 + CORNER_R + half_len:.6f}" contype="{BIT_PAD}" conaffinity="0" condim="4" '
            f'friction="1.2 0.01 0.0001" {CONTACT} rgba="0 0 0 0"/>'
        )
    # drawn: clear walls, frosted faces across the grasp axis, the liquid, a dark rim at the top
    vis = 'contype="0" conaffinity="0"'
    g.append(
        f'<geom type="box" size="{HALF} {HALF} {HEIGHT / 2 - 0.0005}" pos="0 0 {HEIGHT / 2 + 0.0005}" {vis} '
        f'rgba="{GLASS}"/>'
    )
    for sx in (1, -1):
        g.append(
            f'<geom type="box" size="0.0003 {HALF - 0.001} 0.016" pos="{sx * (HALF - 0.0002):.6f} 0 0.022" {vis} '
            f'rgba="0.92 0.93 0.95 0.75"/>'
        )
    g.append(
        f'<geom type="box" size="{HALF - 0.0012} {HALF - 0.0012} 0.009" pos="0 0 0.011" {vis} rgba="{liquid_rgba}"/>'
    )
    g += box_ring(4, HALF - 0.0008, 0.0004, HEIGHT - 0.002, 0.002, f'{vis} rgba="0.15 0.2 0.25 0.9"')
    m = 0.010
    ixx = m * ((2 * HALF) ** 2 + HEIGHT**2) / 12
    return (
        f'<body name="{name}" pos="0 0 0.8"><freejoint name="{name}"/>'
        f'<inertial pos="0 0 {HEIGHT / 2}" mass="{m}" diaginertia="{ixx:.3e} {ixx:.3e} {m * (2 * HALF) ** 2 / 6:.3e}"/>'
        f'<site name="{name}_bottom" pos="0 0 0" size="0.001"/>' + "".join(g) + "</body>\n"
    )


def _square(cx, cy, z0, height, affinity, rgba):
    """A square socket wall: four boxes whose faces stand CLEARANCE outside the cuvette's."""
    return box_ring(
        4,
        HALF + CLEARANCE,
        WALL_T,
        z0,
        height,
        f'contype="0" conaffinity="{affinity}" {CONTACT} rgba="{rgba}"',
        center=(cx, cy),
    )


class CuvetteTransfer(VialTransfer):
    name = "cuvette_transfer"
    view_object, view_target = ("cuvette_a", "cuvette_b"), ("rack",)  # what its cameras must show (envs/cameras.py)
    instruction = "transfer the two glass cuvettes into the diagonal slots of the other rack"
    parts = CUVETTES
    socket_h = SOCKET_H
    depth_ok = DEPTH_OK
    seated_depth = SOCKET_H - 0.0005
    lift = HEIGHT + 0.005  # carried bottom over the rim: clears a seated cuvette's top (33 mm)
    grasp_z = GRASP_Z
    hover = 0.05  # the jaw tips 4 mm over a seated cuvette's top while moving over it
    approach_xy = 0.004  # the open jaws leave 4.75 mm a side
    descend_v = 0.005  # down the 50 mm from the hover without drifting 4 mm sideways
    open_closure = OPEN
    rack_gap = 0.09
    part_yaw = (-np.deg2rad(2.0), np.deg2rad(2.0))
    part_yaw_follows_rack = True
    yaw_period = np.pi / 2

    @dataclasses.dataclass(frozen=True)
    class Config(VialTransfer.Config):
        tolerance_m: float = 0.0003
        tolerance_rad: float = float(np.deg2rad(2.0))
        variation_m: tuple = (0.25, 0.25)
        max_decisions: int = 260

    def objects(self):
        return (
            self.table_plane()
            + rack_xml(_square, RACK_HALF, SOCKET_H, CUVETTES, "0.8 0.88 0.95 0.35", "0.55 0.7 0.85 0.6")
            + source_rack_xml(_square, RACK_HALF, "0.75 0.8 0.85 0.5")
            + cuvette_xml("cuvette_a", BIT_A, "0.2 0.4 0.9 0.8")
            + cuvette_xml("cuvette_b", BIT_B, "0.9 0.25 0.2 0.8")
        )

    def task_metrics(self, d, info):
        g = self.geometry(d)
        return {
            **super().task_metrics(d, info),
            "yaw_a": g["yaw"][0],
            "yaw_b": g["yaw"][1],
            "upright_a": g["upright"][0],
            "upright_b": g["upright"][1],
        }

    def privileged(self, d, info):
        """vial_transfer's vector, then the yaw still to turn: the current cuvette's from its socket and
        the jaws' from its faces (rad, and squashed at 1 degree)."""
        g = self.geometry(d)
        k = info["current"]
        yaw = jnp.stack([g["yaw"][k], g["grasp_yaw"][k]])
        return jnp.concatenate([super().privileged(d, info), yaw, jnp.tanh(yaw / np.deg2rad(1.0))])


DEFAULT_PARAMS = {"grasp_z": GRASP_Z, "insert_step_m": 0.0015, "yaw_error_rad": 0.0}

ENV = CuvetteTransfer
__all__ = ["CuvetteTransfer", "DEFAULT_PARAMS", "ENV", "expert"]
