"""State and action representation (Eq. 21), delta decoding (Eq. 22) and command safety.

Per arm, Eq. 21:
    q_t = [x_rel (6), twist (6), force (3), torque (3), g (n_g)]      (19-D with a gripper)
    u_t = [delta x_cmd (6), g_cmd (n_g)]                              (7-D with a gripper)
where poses are [position; rotation vector]. For the LinkerHand platform
n_g is the number of hand commands (6, see robots/linker_l20.py) instead of
one gripper value. Bimanual platforms concatenate the arms' vectors.

Frames: ``frame="base"`` expresses deltas, twists and wrenches in the arm's
base axes (p' = p + dp, R' = Exp(dr) R); ``frame="tool"`` in the axes of the
reference TCP pose (p' = p + R dp, R' = R Exp(dr)). x_rel uses the same
convention with the episode-start pose as reference.

Safety (``SafeCommander``): every action is checked before anything moves.
Non-finite or malformed actions, per-step translation/rotation beyond the
limits, gripper commands outside [0, 1] and targets outside the workspace box
raise ``UnsafeCommand`` (a ValueError naming the offending value). A measured
force or torque above its limit (``SafeCommander.monitor``, called at the
physics or sensor rate) stops motion: the caller holds the current pose, and
the stop latches, like a protective stop, so every later command raises
``ForceStop`` until ``reset()``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from . import so3
from .so3 import namespace

FRAMES = ("base", "tool")
MODES = ("step", "chunk")


def _check_frame(frame):
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")


def pose_delta(p_ref, R_ref, p, R, frame: str = "base"):
    """[dp; dr] such that apply_delta(p_ref, R_ref, [dp; dr], frame) == (p, R)."""
    _check_frame(frame)
    xp = namespace(p_ref, R_ref, p, R)
    Rt_ref = xp.swapaxes(xp.asarray(R_ref), -1, -2)
    if frame == "base":
        return xp.concatenate([xp.asarray(p) - p_ref, so3.log(xp.asarray(R) @ Rt_ref)], -1)
    dp = (Rt_ref @ (xp.asarray(p) - p_ref)[..., None])[..., 0]
    return xp.concatenate([dp, so3.log(Rt_ref @ R)], -1)


def apply_delta(p_ref, R_ref, z, frame: str = "base"):
    """The pose reached by the delta z = [dp; dr] from (p_ref, R_ref)."""
    _check_frame(frame)
    xp = namespace(p_ref, R_ref, z)
    z, R_ref = xp.asarray(z), xp.asarray(R_ref)
    if frame == "base":
        return xp.asarray(p_ref) + z[..., :3], so3.exp(z[..., 3:]) @ R_ref
    return xp.asarray(p_ref) + (R_ref @ z[..., :3, None])[..., 0], R_ref @ so3.exp(z[..., 3:])


def decode_targets(p_ref, R_ref, deltas, frame: str = "base", mode: str = "step"):
    """Eq. 22: pose targets for k = 1..H_e from deltas (H_e, 6) and the horizon-start pose x_ref.

    step:  x_{t+k} = x_ref (+) z_1 (+) ... (+) z_k   (each delta relative to the previous target)
    chunk: x_{t+k} = x_ref (+) z_k                   (every delta relative to x_ref)
    Returns positions (H_e, 3) and rotations (H_e, 3, 3).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    xp = namespace(p_ref, R_ref, deltas)
    ps, Rs, p, R = [], [], p_ref, R_ref
    for z in deltas:
        p, R = apply_delta(p if mode == "step" else p_ref, R if mode == "step" else R_ref, z, frame)
        ps.append(p)
        Rs.append(R)
    return xp.stack(ps), xp.stack(Rs)


class TcpState(NamedTuple):
    """A controlled point's measured state: position ``p``, rotation ``R``, linear and angular
    velocity ``v``, ``omega``, and the Jacobian ``J`` = [J_p; J_r] (6 x n; None where a reading has
    none, as a hardware driver's state vector needs no Jacobian); numpy or jax arrays alike (a
    pytree, so jitted functions return it)."""

    p: Any
    R: Any
    v: Any
    omega: Any
    J: Any = None


def state_vector(p0, R0, tcp: TcpState, force, torque, gripper, frame: str = "base"):
    """Eq. 21 state q_t = [x_rel, twist, force, torque, gripper] of one arm.

    (p0, R0): TCP pose at the episode start; ``tcp``: its pose and twist now (its J is not read);
    force/torque: the external wrench at the wrist; all given in base axes and re-expressed in the
    current TCP axes for ``frame="tool"``.
    """
    p, R, v, omega = tcp.p, tcp.R, tcp.v, tcp.omega
    xp = namespace(p0, R0, p, R, v, omega, force, torque, gripper)
    x_rel = pose_delta(p0, R0, p, R, frame)
    vecs = [xp.asarray(a) for a in (v, omega, force, torque)]
    if frame == "tool":
        Rt = xp.swapaxes(xp.asarray(R), -1, -2)
        vecs = [(Rt @ a[..., None])[..., 0] for a in vecs]
    g = xp.reshape(xp.asarray(gripper, dtype=x_rel.dtype), x_rel.shape[:-1] + (-1,))
    return xp.concatenate([x_rel, *vecs, g], -1)


@dataclass(frozen=True)
class Representation:
    """How actions are read: frame, delta mode (Eq. 22), executed horizon H_e, command width."""

    n_gripper: int = 1
    frame: str = "base"
    mode: str = "step"
    horizon_exec: int = 3
    control_hz: float = 15.0

    def __post_init__(self):
        _check_frame(self.frame)
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")

    @property
    def state_dim(self) -> int:
        return 18 + self.n_gripper

    @property
    def action_dim(self) -> int:
        return 6 + self.n_gripper


@dataclass(frozen=True)
class SafetyLimits:
    max_translation: float = 0.01  # m per control step (0.15 m/s at 15 Hz)
    max_rotation: float = 0.05  # rad per control step
    workspace_lo: tuple[float, float, float] = (-0.8, -0.8, 0.0)  # TCP box in the base frame, m
    workspace_hi: tuple[float, float, float] = (0.8, 0.8, 0.8)
    max_force: float = 40.0  # N; above it motion stops
    max_torque: float = 4.0  # N m


class UnsafeCommand(ValueError):
    """A command that failed a safety check; it was not executed."""


class ForceStop(UnsafeCommand):
    """A command given while the force-limit stop is latched; it was not executed."""


class SafeCommander:
    """Turns actions into checked pose targets. Nothing here talks to hardware or simulation."""

    def __init__(self, rep: Representation = Representation(), limits: SafetyLimits = SafetyLimits()):
        self.rep, self.limits = rep, limits
        self.stopped: str | None = None  # why the force stop latched, if it has

    def reset(self) -> None:
        """Clear a latched force stop (an operator's or the episode reset's decision)."""
        self.stopped = None

    def check_action(self, u, name: str = "action") -> np.ndarray:
        u = np.asarray(u, dtype=float)
        if u.shape != (self.rep.action_dim,):
            raise UnsafeCommand(f"{name} must have shape ({self.rep.action_dim},), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise UnsafeCommand(f"{name} has non-finite entries: {u.tolist()}")
        g = u[6:]
        if np.any(g < 0.0) or np.any(g > 1.0):
            raise UnsafeCommand(f"{name} gripper command {g.tolist()} is outside [0, 1]")
        return u

    def _check_motion(self, p_from, R_from, p_to, R_to, name):
        L = self.limits
        # The slack lets an action clipped to exactly the limit (clip_action) pass despite rounding.
        dp = float(np.linalg.norm(p_to - p_from))
        if dp > L.max_translation * (1 + 1e-9):
            raise UnsafeCommand(f"{name} translates {dp:.4g} m in one step, limit {L.max_translation} m")
        dr = float(np.linalg.norm(so3.log(R_to @ R_from.T)))
        if dr > L.max_rotation * (1 + 1e-9):
            raise UnsafeCommand(f"{name} rotates {dr:.4g} rad in one step, limit {L.max_rotation} rad")
        lo, hi = np.asarray(L.workspace_lo), np.asarray(L.workspace_hi)
        if np.any(p_to < lo) or np.any(p_to > hi):
            raise UnsafeCommand(
                f"{name} target {np.round(p_to, 4).tolist()} leaves the workspace box "
                f"{list(L.workspace_lo)}..{list(L.workspace_hi)}"
            )

    def targets(self, actions, p_ref, R_ref):
        """Checked targets for H_e actions (H_e, action_dim) from the horizon-start TCP pose.

        Returns (positions (H_e, 3), rotations (H_e, 3, 3), gripper commands (H_e, n_g)).
        Raises UnsafeCommand before returning anything if any action fails,
        and ForceStop while a force stop is latched.
        """
        if self.stopped:
            raise ForceStop(f"force stop latched ({self.stopped}); call reset() before commanding motion")
        if len(actions) < 1 or np.ndim(actions[0]) != 1:  # rows are checked one by one below
            raise UnsafeCommand(f"actions must be a sequence of H_e >= 1 vectors of {self.rep.action_dim}")
        actions = np.stack([self.check_action(u, f"action[{k}]") for k, u in enumerate(actions)])
        p_ref, R_ref = np.asarray(p_ref, float), np.asarray(R_ref, float)
        ps, Rs = decode_targets(p_ref, R_ref, actions[:, :6], self.rep.frame, self.rep.mode)
        prev_p, prev_R = p_ref, R_ref
        for k in range(len(ps)):
            self._check_motion(prev_p, prev_R, ps[k], Rs[k], f"action[{k}]")
            prev_p, prev_R = ps[k], Rs[k]
        return ps, Rs, actions[:, 6:]

    def force_exceeded(self, force, torque) -> str | None:
        """Why the measured external wrench is over a limit, or None when it is not."""
        f, mu = np.asarray(force, float), np.asarray(torque, float)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(mu))):
            return "non-finite wrench reading"  # a broken sensor is treated as a contact alarm
        if np.linalg.norm(f) > self.limits.max_force:
            return f"|force| {np.linalg.norm(f):.3g} N > {self.limits.max_force} N"
        if np.linalg.norm(mu) > self.limits.max_torque:
            return f"|torque| {np.linalg.norm(mu):.3g} N m > {self.limits.max_torque} N m"
        return None

    def monitor(self, force, torque) -> bool:
        """Check a wrench reading; True (and latched) when motion must stop and the pose be held."""
        if not self.stopped:
            self.stopped = self.force_exceeded(force, torque)
        return self.stopped is not None

    def clip_action(self, u) -> np.ndarray:
        """An explicit, opt-in projection of a finite action onto the per-step limits (for teleop/policies)."""
        u = np.array(u, dtype=float)
        for sl, lim in ((slice(0, 3), self.limits.max_translation), (slice(3, 6), self.limits.max_rotation)):
            n = np.linalg.norm(u[sl])
            if n > lim:
                u[sl] *= lim / n
        u[6:] = np.clip(u[6:], 0.0, 1.0)
        return u
