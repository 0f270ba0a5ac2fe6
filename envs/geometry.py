"""Small rigid-body helpers and MJCF primitives the tasks share: quaternions, yaw, angle wrapping,
polygonal walls, and the collision classes of task geoms."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = [
    "BIT_A",
    "BIT_B",
    "BIT_C",
    "BIT_PAD",
    "BIT_ROBOT",
    "box_ring",
    "heading",
    "quat_mul",
    "quat_to_mat",
    "wrap",
    "yaw_quat",
]

# Collision bits used by the task files (robots/_xml.py: robot geoms contype 2,
# conaffinity 1, so they touch every geom whose contype has bit 1).
BIT_PAD = 1  # what the gripper pads / fingers touch
BIT_ROBOT = 2
BIT_A = 4  # task-specific classes
BIT_B = 8
BIT_C = 16


def quat_mul(a, b):
    """The Hamilton product a b of quaternions (w, x, y, z): rotation b, then a."""
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_to_mat(q):
    """The rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_quat(yaw):
    """The quaternion of a turn by ``yaw`` about world z."""
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def wrap(x, period=2 * np.pi):
    """Angles x wrapped to [-period / 2, period / 2): the smallest turn for a footprint with that
    rotational period (pi / 2 for a square)."""
    return jnp.mod(x + period / 2, period) - period / 2


def heading(R):
    """Yaw of the x axis of rotation matrices R [..., 3, 3] about world z."""
    return jnp.arctan2(R[..., 1, 0], R[..., 0, 0])


def box_ring(
    n: int, r_in: float, wall_t: float, z0: float, height: float, attrs: str, phase: float = 0.0, center=(0.0, 0.0)
) -> list:
    """MJCF geoms of a polygonal wall: ``n`` boxes (half thickness ``wall_t``) whose inner faces are
    tangent to a circle of radius ``r_in`` about a vertical axis through ``center`` (body frame),
    from ``z0`` up ``height``; box i faces the angle 2 pi (i + phase) / n. Neighbours overlap at
    the corners (5% wider), so no gap opens between them. ``attrs``: contact bits, solver
    parameters and colour. The walls of every socket, neck, bore and skirt of the tasks."""
    half_w = (r_in + 2 * wall_t) * np.tan(np.pi / n) * 1.05
    r = r_in + wall_t
    out = []
    for i in range(n):
        a = 2 * np.pi * (i + phase) / n
        out.append(
            f'<geom type="box" size="{wall_t} {half_w:.6f} {height / 2}" pos="{center[0] + r * np.cos(a):.6f} '
            f'{center[1] + r * np.sin(a):.6f} {z0 + height / 2}" quat="{np.cos(a / 2):.8f} 0 0 {np.sin(a / 2):.8f}" '
            f"{attrs}/>"
        )
    return out
