"""Scripted-expert primitives the tasks share: per-episode injected errors and the pick and insert
feedback laws (smooth in the state, ``ramp`` blends, no thresholds), each used by several task
files, which import them from here rather than from one another."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

if TYPE_CHECKING:
    from .arm_env import ArmEnv

__all__ = [
    "HOVER",
    "LIFT",
    "ROT_SHARE",
    "ROT_STEP",
    "expert_path",
    "insert",
    "lateral_offset",
    "pick",
    "ramp",
    "yaw_offset",
]

# The scripted experts' largest rotation per control step (rad) when they bring the tool back to
# its home orientation: three executed steps match the 0.04 rad a decision they used to command.
ROT_STEP = 0.013
# The share of the remaining rotation error an expert turns each control step (below ROT_STEP).
# Turning all of it at once put a decision's whole turn in its first step and none in the next
# two, so that a label depended on the step within its decision, which the policy does not see
# (a linear fit of the stopper's per-step turn labels on the observation: R^2 0.44-0.49 before,
# 0.75-0.87 with this law; 80 DART demonstrations). The stopper's expert uses it
# (arm_deltas(rot_share=ROT_SHARE)); the other tasks' experts still turn all at once, as their
# tolerance tests were measured with.
ROT_SHARE = 1.0 / 3.0


def expert_path(p, goal, vmax, horizon, share=1.0):
    """Step-mode deltas (horizon, 3) moving p towards goal: each step ``share`` of what remains,
    at most vmax. With share 1 a step takes all that remains once it is within vmax (and the
    rest of the chunk is still); with share < 1 every step takes the same share of the
    remaining error, so that the step a state is given does not depend on where in its
    decision it falls (the law is the same from every state)."""

    def body(cur, _):
        dp = goal - cur
        dp = dp * jnp.minimum(share, vmax / jnp.maximum(jnp.linalg.norm(dp), 1e-12))
        return cur + dp, dp

    return jax.lax.scan(body, p, None, length=horizon)[1]


def ramp(x, lo, hi):
    """A smooth 0-to-1 step of x between lo and hi (cubic smoothstep): the experts blend their
    goals with it instead of switching at a threshold, so a chunk is a continuous function of
    what the policy observes."""
    t = jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def lateral_offset(state, magnitude):
    """A per-episode horizontal error vector of the given length, direction from the episode seed."""
    a = (state.info["episode_seed"].astype(jnp.float32) / 4294967296.0) * 2 * jnp.pi
    return magnitude * jnp.array([jnp.cos(a), jnp.sin(a), 0.0])


def yaw_offset(state, magnitude):
    """A per-episode yaw error of the given size about z, its sign from the episode seed (a bit
    that ``lateral_offset``'s direction hardly depends on)."""
    sign = ((state.info["episode_seed"] >> 7) & 1).astype(jnp.float32) * 2.0 - 1.0
    return sign * magnitude


HOVER = 0.06  # TCP height over the grasp point while far from it
LIFT = 0.02  # plug height over the rim while carrying


def pick(env: ArmEnv, state, tcp, part, R_part, grasp_z, extra_error=0.0):
    """The free phase of a pick: (TCP goal, gripper command, speed) towards a grasp ``grasp_z`` above
    ``part`` (a point on the part's axis, ``R_part`` its orientation) on the table.
    ``extra_error`` (m) counts as lateral error too: a caller that must turn the jaws first passes
    the turn times a lever, so that the jaws stay up until it is done.

    The goal sinks from HOVER over the grasp point to the grasp point as the lateral error falls
    from 8 mm to 1 mm (rising first when far and low); the gripper closes as the TCP comes within
    4 mm -> 1.5 mm of the grasp point, and opens again if the part is not there (but not while the
    part is lifted and within 12 mm of the jaws)."""
    up = jnp.array([0.0, 0.0, 1.0])
    grasp_pt = part + R_part @ up * grasp_z
    to_g = grasp_pt - tcp
    d_xy = jnp.maximum(jnp.linalg.norm(to_g[:2]), extra_error)
    goal = grasp_pt + HOVER * ramp(d_xy, 0.001, 0.008) * up
    hold_xy = ramp(d_xy, 0.004, 0.008) * (1.0 - ramp(tcp[2], goal[2] - 0.02, goal[2] - 0.01))
    goal = goal.at[:2].add(hold_xy * (tcp - goal)[:2])
    near, aloft = jnp.maximum(jnp.linalg.norm(to_g), extra_error), ramp(part[2] - env.table_z, 0.003, 0.006)
    # Close at the grasp point; never let go of a part that is off the table and in the jaws
    # (one tilted in a slipping grasp would otherwise be dropped onto its target).
    grip = jnp.maximum(1.0 - ramp(near, 0.0015, 0.004), aloft * (1.0 - ramp(near, 0.012, 0.02)))
    v = 0.004 + 0.006 * ramp(d_xy, 0.002, 0.008)
    return goal, grip, v


def insert(state, part, rim, depth, lateral, lateral_error_m, sink, lift=LIFT, extra_error=0.0):
    """The held phase of an insertion: (goal of the held ``part`` point, speed, inside) for putting
    it ``sink`` below ``rim`` (the target's entry centre), aimed off by the injected lateral error.
    ``extra_error`` (m) counts as lateral error too (a part still to be turned: the turn times the
    part's half length, how far its ends are off).

    The part's goal height over the rim falls from ``lift`` (lateral error >= 4 mm) to 2 mm at
    0.3 mm, holds there down to 0.15 mm and sinks below 0.1 mm (a part must not reach the rim
    before it is aligned, and the push must be firm once it is, where a proportional command
    would stall against friction); a part that lands on the rim misaligned is lifted off it by the
    same law, one that is 1 mm in (``inside``, 0 to 1) is pushed on whatever its lateral error (the
    walls hold it: a nudge at entry is no reason to pull it out again); far and low it rises first.
    ``depth``/``lateral``: the part below the rim and off its axis."""
    target = rim + lateral_offset(state, lateral_error_m)
    en = jnp.maximum(jnp.linalg.norm((target - part)[:2]), extra_error)
    h = -sink + (sink + 0.002) * ramp(en, 0.0001, 0.00015) + (lift - 0.002) * ramp(en, 0.0003, 0.004)
    inside = ramp(depth, 0.0, 0.001) * (1.0 - ramp(lateral, 0.001, 0.002))  # below the rim, over the axis
    h = inside * -sink + (1.0 - inside) * h
    goal = jnp.array([target[0], target[1], rim[2] + h])
    hold_xy = ramp(en, 0.004, 0.008) * (1.0 - ramp(part[2], rim[2] + lift - 0.01, rim[2] + lift - 0.005))
    goal = goal.at[:2].add(hold_xy * (part - goal)[:2])
    v = 0.0015 + 0.0085 * ramp(en, 0.002, 0.004)
    return goal, v, inside
