"""What the two liquid-handling tasks share (bulb_dropper_transfer, pipette_transfer_and_ejection).

- A thumb-operated tool held in the LinkerHand L20's pinch: the tool is welded to the palm (standing in
  for the barrel grasp the simplified L20 cannot close around a vertical barrel) and let go for good
  once the holding fingers (middle, ring, little) open below ``HOLD_MIN``; its thumb-side wall (the
  dropper's bulb, the pipette's plunger button) is a body on a spring-loaded slide joint pressed by
  the thumb tip, so the compression is measured, not commanded.
- Glassware walls as rings of vertical capsules (``capsule_ring``).
- The abstract volume bookkeeping (``exchange``): per control period a rise in compression expels
  liquid first (the tool points down), a fall draws liquid where the tip is submerged and air
  elsewhere; what is expelled goes back to the source when submerged, into the target when the tip
  is inside it, and is spilled anywhere else.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from robots import get_end_effector

from .geometry import BIT_PAD, quat_mul

# thumb-pressed wall of the tool: a capsule on a slide joint, flush with the tool's surface at rest
WALL_R, WALL_HALF = 0.004, 0.006
STROKE = 0.005  # wall travel at full compression
K_WALL = 600.0  # N/m: about 3 N for a full press
V_STROKE = 1.0  # mL displaced by a full press
SLACK = 0.03  # fraction of the stroke taken up before anything is displaced
# the tool's thumb-side wall centre in the TCP frame (the thumb/index pinch)
WALL_IN_TCP = (0.004, -0.002, -0.006)
HOLD_MIN = 0.25  # mean holding-finger flexion below which the tool is let go
CONTACT = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'
RUBBER = 'rgba="0.75 0.15 0.1 1"'


def tool_in_palm(z_wall: float):
    """Pose (tip position, quaternion) in the L20's palm (= flange) frame of a tool held at the pinch
    whose thumb-side wall is ``z_wall`` above its tip; the tool's z up is the palm's -z."""
    tcp = np.asarray(get_end_effector("linker_l20").tcp.xyz)
    return tcp + np.asarray(WALL_IN_TCP) + np.array([0.0, 0.0, z_wall]), np.array([0.0, 1.0, 0.0, 0.0])


def hold_weld(name: str, body1: str, body2: str, pose) -> str:
    """A weld holding ``body2`` at ``pose`` (position, quaternion) in ``body1``'s frame."""
    pos, quat = pose
    return (
        f'<weld name="{name}" body1="{body1}" body2="{body2}" relpose="{pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f} '
        f'{quat[0]} {quat[1]} {quat[2]} {quat[3]}" solref="0.005 1" solimp="0.99 0.999 0.0005"/>'
    )


def held_pose(kin, palm_b: int, pose):
    """World pose (position, quaternion: a free joint's 7 values) of a tool held at ``pose`` in the
    palm, from ``kin`` (an mjx.Data after kinematics)."""
    pos, quat = pose
    tip = kin.xpos[palm_b] + kin.xmat[palm_b] @ jnp.asarray(pos)
    return jnp.concatenate([tip, quat_mul(kin.xquat[palm_b], jnp.asarray(quat))])


def capsule_ring(n, rc, r, z0, z1, contact_bits, rgba) -> list[str]:
    """``n`` vertical capsules of radius ``r`` on a circle of radius ``rc``, from z0 to z1: a glass
    wall whose bore admits a probe of radius p about ``rc - r - p`` off the axis facing a capsule."""
    out = []
    for i in range(n):
        a = 2 * np.pi * (i + 0.5) / n
        x, y = rc * np.cos(a), rc * np.sin(a)
        out.append(
            f'<geom type="capsule" size="{r}" fromto="{x:.6f} {y:.6f} {z0:.6f} {x:.6f} {y:.6f} {z1:.6f}" '
            f'contype="0" conaffinity="{contact_bits}" {CONTACT} rgba="{rgba}"/>'
        )
    return out


def thumb_wall_xml(joint: str, z: float, half_y: float) -> str:
    """The thumb-pressed wall: a body ``joint`` at height ``z`` on the tool's axis, ``half_y`` the
    tool's half width on the thumb side. Its priority makes its stiff contact parameters win over
    the finger's defaults (mixed, the thumb sank millimetres into it)."""
    wy = half_y - WALL_R
    return (
        f'<body name="{joint}_wall" pos="0 {wy:.6f} {z}">'
        f'<joint name="{joint}" type="slide" axis="0 -1 0" range="0 {STROKE}" stiffness="{K_WALL}" '
        f'damping="2" armature="0.05" solreflimit="0.004 1" solimplimit="0.99 0.999 0.0005"/>'
        '<inertial pos="0 0 0" mass="0.001" diaginertia="1e-8 1e-8 1e-8"/>'
        f'<geom name="{joint}_wall" type="capsule" size="{WALL_R} {WALL_HALF}" contype="{BIT_PAD}" '
        f'conaffinity="0" priority="1" friction="1 0.005 0.0001" {CONTACT} {RUBBER}/></body>'
    )


def compression(q):
    """Compression (0..1) from the wall's slide position; the first 3% of the stroke is slack, so
    wall jitter under arm accelerations pumps nothing."""
    return jnp.clip((q / STROKE - SLACK) / (1.0 - SLACK), 0.0, 1.0)


def holding(q_fingers, finger_range):
    """The holding fingers' mean flexion (fractions of their range) still holds the tool."""
    return jnp.mean(q_fingers / finger_range) >= HOLD_MIN


def exchange(info: dict, c, submerged, in_target, source: str, capacity: float) -> dict:
    """One control period's volumes (mL): ``info`` holds ``v_<source>``, ``v_drop`` (in the tool),
    ``v_tgt``, ``v_spill`` and ``c_prev`` (the last compression); ``c`` is the compression now."""
    info = dict(info)
    dc = c - info["c_prev"]
    expelled = jnp.minimum(jnp.maximum(dc, 0.0) * V_STROKE, info["v_drop"])  # squeezed: liquid first
    intake = jnp.maximum(-dc, 0.0) * V_STROKE  # released: liquid if submerged, else air
    src = f"v_{source}"
    drawn = jnp.where(submerged, jnp.minimum(intake, jnp.minimum(info[src], capacity - info["v_drop"])), 0.0)
    to_src = jnp.where(submerged, expelled, 0.0)
    to_tgt = jnp.where(in_target & ~submerged, expelled, 0.0)
    info["v_drop"] = info["v_drop"] - expelled + drawn
    info[src] = info[src] + to_src - drawn
    info["v_tgt"] = info["v_tgt"] + to_tgt
    info["v_spill"] = info["v_spill"] + expelled - to_src - to_tgt
    info["c_prev"] = c
    return info


def vessel_goal(tip, goal_xy, goal_z, rim_z, near, travel):
    """The experts' tip goal towards a vessel: across at the ``travel`` height (straight up out of a
    vessel first), aligned over ``goal_xy`` no lower than 15 mm over the rim, then down to ``goal_z``
    once within ``near`` (3 ``near`` once on the way down, so the arm's small lateral drift while
    descending does not send it back up). Returns the goal and the lateral distance to ``goal_xy``."""
    exy = jnp.linalg.norm(goal_xy - tip[:2])
    far = exy > 0.02
    descending = tip[2] < rim_z + 0.012
    z_far = jnp.clip(tip[2], travel, travel + 0.05)
    z_align = jnp.clip(tip[2], rim_z + 0.015, travel + 0.05)
    z = jnp.where(far, z_far, jnp.where(exy > jnp.where(descending, 3 * near, near), z_align, goal_z))
    xy = jnp.where(far & (tip[2] < travel - 0.005), tip[:2], goal_xy)
    return jnp.concatenate([xy, z[None]]), exy
