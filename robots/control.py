"""Cartesian impedance laws of the paper's robot deployment (Section III-D, Eqs. 19-20).

Pure functions on numpy or jax arrays (the namespace follows the inputs), so
one implementation serves an MJX physics substep under jit and a real robot's
numpy loop. Poses and twists are in the controller's reference frame (the arm
base, B in Eq. 19 and C in Eq. 20): p (3,), R (3, 3), linear velocity v (3,)
and angular velocity omega (3,), both of the controlled point, in that frame.
Leading batch dimensions broadcast.

Gains may be scalars, per-axis vectors, or full matrices (applied as K @ x).
"""

from __future__ import annotations

from dataclasses import dataclass

from . import so3
from .interface import TcpState
from .so3 import namespace


@dataclass(frozen=True)
class Gains:
    """Controller gains; UR force mode (Eq. 19) uses kp, kv, kr, kw, sat_p, sat_v; FR3 (Eq. 20) all."""

    kp: float = 3000.0  # N/m
    kv: float = 120.0  # N s/m
    kr: float = 120.0  # N m/rad
    kw: float = 6.0  # N m s/rad
    sat_p: float = 0.02  # m
    sat_v: float = 0.5  # m/s
    sat_r: float = 0.3  # rad (Eq. 20 error saturation, rotational part)
    kn: float = 10.0  # null-space stiffness, N m/rad (Eq. 20)
    dn: float = 2.0  # null-space damping


def sat(x, b):
    """sat_b(x) = clip(x, -b, b), elementwise; b scalar or per-axis."""
    return namespace(x, b).clip(x, -b, b)


def _gain(K, x):
    xp = namespace(K, x)
    K = xp.asarray(K)
    return (K @ x[..., None])[..., 0] if K.ndim == 2 else K * x


def rotation_error(R_des, R):
    """e_R = Log(R_des R^T)^vee: the rotation taking R to R_des, in the reference frame."""
    xp = namespace(R_des, R)
    return so3.log(xp.asarray(R_des) @ xp.swapaxes(xp.asarray(R), -1, -2))


def ur_force_mode_wrench(p_des, R_des, p, R, v, omega, *, kp, kv, kr, kw, sat_p, sat_v, f_c):
    """Eq. 19, the Cartesian PD wrench UR's forceMode applies:

        f  = K_p sat_{delta_p}(p_des - p) - K_v sat_{delta_v}(v)
        mu = f_c^{-1} (K_R e_R - K_omega omega),   e_R = Log(R_des R^T)^vee

    Returns w = [f; mu] (..., 6). In simulation the wrench becomes joint
    torques J^T w plus gravity and Coriolis compensation, which the UR
    controller adds itself in force mode.
    """
    xp = namespace(p_des, R_des, p, R, v, omega)
    f = _gain(kp, sat(xp.asarray(p_des) - p, sat_p)) - _gain(kv, sat(xp.asarray(v), sat_v))
    mu = (_gain(kr, rotation_error(R_des, R)) - _gain(kw, xp.asarray(omega))) / f_c
    return xp.concatenate([f, mu], -1)


def nullspace_projector(J):
    """N = I - J^T pinv(J^T) (n x n): removes the part of a torque that a task wrench could produce.

    J^T pinv(J^T) projects onto the range of J^T (torques of the form J^T F),
    so N tau lies in the null space of J: pinv(J^T) N tau = 0 and J N tau = 0.
    """
    xp = namespace(J)
    J = xp.asarray(J)
    Jt = xp.swapaxes(J, -1, -2)
    return xp.eye(J.shape[-1]) - Jt @ xp.linalg.pinv(Jt)


def franka_impedance_torque(J, p_des, R_des, p, R, v, omega, q, dq, q0, tau_c, *, kp, kd, kn, dn, sat):
    """Eq. 20, the torque-level Cartesian impedance law used on the Franka:

        tau = J^T (K_p e - K_d nu) + N (K_N (q0 - q) - D_N dq) + tau_C
        e   = sat_c([p_des - p; e_R]),  nu = [v; omega],  N = I - J^T pinv(J^T)

    J is the (..., 6, n) Jacobian of the controlled point ([linear; angular]
    rows, reference-frame axes), tau_C the Coriolis (and, in simulation,
    gravity) compensation. ``sat`` bounds the 6-D pose error (scalar or per
    axis); the posture term only acts in the task's null space.
    """
    xp = namespace(J, p_des, R_des, p, R, v, omega, q, dq, q0, tau_c)
    J = xp.asarray(J)
    # The keyword ``sat`` (the bound, as the interface names it) shadows the function; clip directly.
    e = xp.clip(xp.concatenate([xp.asarray(p_des) - p, rotation_error(R_des, R)], -1), -sat, sat)
    nu = xp.concatenate([xp.asarray(v), xp.asarray(omega)], -1)
    wrench = _gain(kp, e) - _gain(kd, nu)
    tau_task = (xp.swapaxes(J, -1, -2) @ wrench[..., None])[..., 0]
    posture = _gain(kn, xp.asarray(q0) - q) - _gain(dn, xp.asarray(dq))
    tau_null = (nullspace_projector(J) @ posture[..., None])[..., 0]
    return tau_task + tau_null + tau_c


def joint_torques_from_wrench(J, w, bias):
    """tau = J^T w + bias: how a Cartesian wrench is applied in simulation (bias = qfrc_bias)."""
    xp = namespace(J, w, bias)
    return (xp.swapaxes(xp.asarray(J), -1, -2) @ xp.asarray(w)[..., None])[..., 0] + bias


def joint_torque(law: str, gains: Gains, tcp: TcpState, bias, p_des, R_des, q=None, dq=None, q_home=None):
    """One arm's joint torques towards (p_des, R_des) under its controller, as in simulation:
    "ur_force_mode" is Eq. 19's wrench as J^T w plus ``bias`` (gravity/Coriolis, qfrc_bias);
    "franka_impedance" is Eq. 20 with its posture term pulling the joints q towards ``q_home``.
    ``tcp`` (pose, twist and Jacobian J) is in the controller's reference frame (the arm base)."""
    g, p, R, v, omega, J = gains, tcp.p, tcp.R, tcp.v, tcp.omega, tcp.J
    if law == "ur_force_mode":
        w = ur_force_mode_wrench(
            p_des, R_des, p, R, v, omega, kp=g.kp, kv=g.kv, kr=g.kr, kw=g.kw, sat_p=g.sat_p, sat_v=g.sat_v, f_c=1.0
        )
        return J.T @ w + bias
    if law != "franka_impedance":
        raise ValueError(f"law must be 'ur_force_mode' or 'franka_impedance', got {law!r}")
    xp = namespace(J)
    kp = xp.array([g.kp] * 3 + [g.kr] * 3)
    kd = xp.array([g.kv] * 3 + [g.kw] * 3)
    sat = xp.array([g.sat_p] * 3 + [g.sat_r] * 3)
    return franka_impedance_torque(
        J, p_des, R_des, p, R, v, omega, q, dq, xp.asarray(q_home), bias, kp=kp, kd=kd, kn=g.kn, dn=g.dn, sat=sat
    )
