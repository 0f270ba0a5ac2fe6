"""A simulated operator: the human in the loop of Stage II (paper Section III-D, IV-A).

It watches each proposed chunk the way the paper's operators do. At a
critical phase of the task (the env's ``operator_view``: e.g. the stopper in
hand over the bottle) it takes over when the proposal would violate the
tolerance: the TCP displacement the proposal commands over the executed
steps differs laterally from the operator's own intent (the task's scripted
expert, without error) by more than the tolerance, or the proposal advances
along the insertion axis while the held part is misaligned by more than the
tolerance (laterally, or about z where the view gives a ``yaw_error`` and
the task an angular ``tolerance_rad``; such a task's proposal also may not
turn the TCP about z by more than that tolerance away from the intent).
"Lateral" is perpendicular to that axis: straight down unless the view gives
an ``axis`` (tube brushing inserts sideways). It also takes
over when progress has stalled for ``stall_decisions`` decisions, and in any
phase when the proposal's gripper/hand command over the executed steps
differs from the intent's by more than half its range (closing on nothing,
letting go of the part). It keeps watching the
proposals while in control and hands back once recovered: the critical
phase is over, or the part is aligned within half the tolerance and the
current proposal is acceptable (tolerance take-over); the phase it took
over in is done (the view's ``phase`` has advanced, e.g. the stopper is
grasped; a view without one: progress regained) and an acceptable proposal
(stall take-over: handing back after a few millimetres left a stalled
grasp to the policy that stalled it); at least ``min_hold`` decisions each
time, at most ``max_hold``.

``takeover`` chooses how eager the tolerance take-over is. "deviation" (the rule above, the
default, under which every task's operator tests were written): the
proposal's path may not differ from the intent's by more than the tolerance, so a policy that
would have succeeded its own way is taken over too (from a Stage I that succeeds alone in 47%
of its trials, this operator took over in every one of 56 Stage-II episodes). "imminent": only
what would fail the trial on its next executed steps, the way an operator who lets the
policy work intervenes: within ``IMMINENT_GAP_M`` of the target along the insertion axis
once the executed steps have run (the view's ``error`` along it: the rim for the stopper,
whose policies align as they descend), the part is carried out of the tolerance or further
out of it (the lateral error after the proposal's displacement exceeds the tolerance and the
error now), or advances while misaligned (as above); or it closes the gripper where the intent keeps it open
(closing on nothing, crushing), or opens it while holding the part (a late close is no
failure yet: the stall rule watches it). The stall rule and the hand-back are the same.
Measured on the stopper only (docs/results.md): from a 47% Stage I, 10 robot minutes of
Stage II with "imminent" raised the training episodes the policy finished without the operator
from 0 of 13 to 8 of 13 (its control arm, never updated: 0 then 2), and the paired trials from
22/60 to 28/60; from the 95% Stage I it lost 5 of 40 trials and gained 1.

Every command stays in the range the policy can output: within ``limits``
(the demonstrations' per-step range in env units, which the task's
``TaskIO.to_env`` clips the policy to) where given, and the keyboard's
coarse rotation key is the experts' largest per-step turn
(``envs.experts.ROT_STEP``).

Corrections come through one of the paper's interfaces, chosen per task
(``env.operator_interface``):
- "keyboard": fixed six-DoF increments in a fixed task frame (world axes),
  coarse or fine; per control step each axis gets at most one key press,
  coarse when the remaining intended motion on that axis exceeds the coarse
  step, fine when it exceeds half the fine step, none otherwise;
- "master": continuous master-arm motion, the intended deltas with a small
  scale (mapping) error, plus tremor: the hand's offset from the intended
  pose is an AR(1) process (std 0.3 mm, correlation 0.8 per step), and each
  delta carries its change.
The gripper/hand command is passed through from the intent.

Each call is recorded (``records``: step, intervened, reason, takeover
(this call began a take-over), proposal, executed chunk; ``last_takeover``
is the reason when the last call began one, else None; ``last_intent`` the
intended chunk, within the limits, when the last call intervened, else None),
so c_t and intervention counts in low-level action steps follow the paper's
definitions: ``intervention_steps = executed_steps * #intervened decisions``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .experts import ROT_STEP

# How eager the tolerance take-over is (SimulatedOperator's ``takeover``; see the module docstring).
TAKEOVER_RULES = ("deviation", "imminent")
# "imminent": how close along the insertion axis (m) a misaligned part may come before the
# operator takes over (the stopper's policies align as they descend to the neck).
IMMINENT_GAP_M = 0.003


@dataclass
class Keyboard:
    # Per axis: all three at once stay within the experts' fastest 1 cm per control step.
    coarse_m: float = 0.005
    fine_m: float = 0.0002
    coarse_rad: float = ROT_STEP  # the experts' largest turn per control step
    fine_rad: float = 0.002


@dataclass(frozen=True)
class MasterArm:
    tremor_m: float = 0.0003  # std of the hand's offset from the intended pose, m
    tremor_corr: float = 0.8  # per-step correlation of that offset (AR(1))
    tremor_rad: float = 0.003  # std of the rotational offset, rad
    scale_error: float = 0.02  # master-to-slave mapping error (fraction)


class SimulatedOperator:
    def __init__(
        self,
        env,
        interface: str | None = None,
        executed_steps: int = 3,
        stall_decisions: int = 8,
        min_hold: int = 2,
        max_hold: int = 40,
        keyboard: Keyboard | None = None,
        master: MasterArm = MasterArm(),
        expert=None,
        limits=None,
        takeover: str = "deviation",
    ):
        from . import scripted_expert

        if takeover not in TAKEOVER_RULES:
            raise ValueError(f"operator takeover must be one of {TAKEOVER_RULES}, got {takeover!r}")
        self.takeover = takeover
        self.env = env
        self.interface = interface or getattr(env, "operator_interface", "keyboard")
        if self.interface not in ("keyboard", "master"):
            raise ValueError(f"interface must be 'keyboard' or 'master', got {self.interface!r}")
        self.executed_steps, self.stall_decisions = executed_steps, stall_decisions
        self.min_hold, self.max_hold = min_hold, max_hold
        # a task may set its own key steps (env.operator_keyboard: a loaded rack wants small ones)
        self.keyboard = keyboard or getattr(env, "operator_keyboard", None) or Keyboard()
        self.master = master
        # (lo, hi) per action dim, env units: every command is clipped to it (None: unclipped).
        self.limits = None if limits is None else tuple(np.asarray(x, np.float64) for x in limits)
        if self.limits is not None and any(x.shape != (env.action_size,) for x in self.limits):
            raise ValueError(
                f"operator limits must be two arrays of shape ({env.action_size},), got "
                f"{[x.shape for x in self.limits]}"
            )
        intent = expert or scripted_expert(env.name, 0.0, env=env)

        def view(st):
            return env.operator_view(st.data, st.info)

        def bases(st):
            return jnp.stack([env.base_frame(st.data, s)[1] for s in env.slots])

        self._bases = jax.jit(bases)
        # What each decision reads, as one program: one transfer of the State and one of the
        # results per decision instead of three (a State on the host is about 150 KB).
        self._perceive = jax.jit(lambda st: (view(st), bases(st), intent(st, jax.random.key(0))))
        self.reset()

    def spawn(self) -> SimulatedOperator:
        """Another robot's operator: the same rule and compiled functions (the scripted expert's
        and the views'), its own episode state. Everything an episode changes is set in
        ``reset``, so the copy shares nothing mutable."""
        new = copy.copy(self)
        new.reset()
        return new

    # -- episode state ----------------------------------------------------------
    def reset(self) -> None:
        self.active = False
        self.reason = None
        self.last_takeover = None
        self.last_intent = None
        self.hold = 0
        self.phase_at_takeover = None
        self.hold_for_phase = False
        self.progress: list[float] = []
        self.progress_at_takeover = -np.inf
        self.tremor = np.zeros((len(self.env.slots), 6))  # master hand offset, world
        self.records: list[dict] = []

    @property
    def intervention_steps(self) -> int:
        return self.executed_steps * sum(r["intervened"] for r in self.records)

    # -- geometry of a chunk --------------------------------------------------------
    def _displacement(self, chunk, Rb):
        """World TCP displacement of each arm over the executed steps of a base-frame chunk."""
        out = []
        for i, sl in enumerate(self.env.action_slices()):
            out.append(Rb[i] @ chunk[: self.executed_steps, sl][:, :3].sum(0))
        return np.stack(out)

    def _turn(self, chunk, Rb):
        """Each arm's rotation about world z over the executed steps of a base-frame chunk (rad)."""
        return np.array(
            [
                (Rb[i] @ chunk[: self.executed_steps, sl][:, 3:6].sum(0))[2]
                for i, sl in enumerate(self.env.action_slices())
            ]
        )

    @staticmethod
    def _axis(view):
        """The task's insertion direction (world); straight down unless its operator_view says otherwise."""
        return np.asarray(view.get("axis", (0.0, 0.0, -1.0)), dtype=np.float64)

    @staticmethod
    def _lateral(v, axis):
        """The part of v (rows) perpendicular to the insertion axis."""
        return v - (v @ axis)[..., None] * axis

    def _grip_differences(self, proposal, intent) -> list[np.ndarray]:
        """Per arm with a gripper/hand (dims past its six): proposal minus intent over the
        executed steps."""
        h = self.executed_steps
        return [
            proposal[:h, sl][:, 6:] - intent[:h, sl][:, 6:] for sl in self.env.action_slices() if sl.stop - sl.start > 6
        ]

    def _grip_deviation(self, proposal, intent) -> float:
        """Largest difference of the gripper/hand command between the proposal and the intent."""
        return max((float(np.max(np.abs(g))) for g in self._grip_differences(proposal, intent)), default=0.0)

    def _grip_fails(self, view, proposal, intent) -> bool:
        """The proposal closes the gripper where the intent keeps it open (closing on nothing,
        crushing), or opens it while holding the part; a late close is no failure yet."""
        held = "phase" not in view or float(view["phase"]) >= 1
        return any(np.max(g) > 0.5 or (held and np.max(-g) > 0.5) for g in self._grip_differences(proposal, intent))

    def _violates(self, view, proposal, intent, Rb):
        if self.takeover == "imminent":
            return self._fails_next(view, proposal, intent, Rb)
        # Closing on nothing or letting go of the part is caught in every phase.
        if self._grip_deviation(proposal, intent) > 0.5:
            return True
        if not view["critical"]:
            return False
        dp, di = self._displacement(proposal, Rb), self._displacement(intent, Rb)
        tol, axis = self._tolerance(view), self._axis(view)
        lateral_dev = np.max(np.linalg.norm(self._lateral(dp - di, axis), axis=-1))
        misaligned = np.linalg.norm(self._lateral(view["error"], axis)) > tol or self._yaw_off(view, 1.0)
        advancing = np.max(dp @ axis) > 0.0005
        tol_rad = getattr(self.env, "tolerance_rad", None)
        turn_dev = (
            tol_rad is not None
            and "yaw_error" in view
            and np.max(np.abs(self._turn(proposal, Rb) - self._turn(intent, Rb))) > tol_rad
        )
        return bool(lateral_dev > tol or turn_dev or (advancing and misaligned))

    def _fails_next(self, view, proposal, intent, Rb) -> bool:
        """The "imminent" rule: the proposal's executed steps would fail the trial."""
        if self._grip_fails(view, proposal, intent):
            return True
        if not view["critical"]:
            return False
        dp, tol, axis = self._displacement(proposal, Rb), self._tolerance(view), self._axis(view)
        err = np.asarray(view["error"], np.float64)  # target - part (or - TCP), world
        now = np.linalg.norm(self._lateral(err, axis))
        after = np.linalg.norm(self._lateral(err[None] - dp, axis), axis=-1)  # after each arm's displacement
        misaligned = now > tol or self._yaw_off(view, 1.0)
        advancing = np.max(dp @ axis) > 0.0005
        # Misalignment fails only at contact: within IMMINENT_GAP_M of the target along the axis
        # once the executed steps have run (a policy aligning as it descends is left to it).
        near = float(err @ axis) - np.max(dp @ axis) < IMMINENT_GAP_M
        return bool(near and (np.any((after > tol) & (after > now)) or (advancing and misaligned)))

    def _tolerance(self, view) -> float:
        """The lateral tolerance of the current critical phase: the view's own where it gives one
        (a grasp's), else the task's."""
        return float(view["tolerance"]) if "tolerance" in view else self.env.tolerance_m

    def _yaw_off(self, view, fraction):
        """The held part turned about z from its target by more than ``fraction`` of the angular
        tolerance (tasks whose view gives a ``yaw_error`` and whose env has ``tolerance_rad``)."""
        tol = getattr(self.env, "tolerance_rad", None)
        return tol is not None and "yaw_error" in view and abs(float(view["yaw_error"])) > fraction * tol

    def _stalled(self):
        k = self.stall_decisions
        if len(self.progress) <= k:
            return False
        return self.progress[-1] - self.progress[-1 - k] < 0.001

    # -- corrections --------------------------------------------------------------------
    def _keyboard(self, intent, Rb):
        kb, out = self.keyboard, np.array(intent, dtype=np.float64)
        for i, sl in enumerate(self.env.action_slices()):
            R = Rb[i]
            want_p = intent[:, sl][:, :3] @ R.T  # intended world deltas, rows
            want_r = intent[:, sl][:, 3:6] @ R.T
            rem_p, rem_r = want_p.sum(0), want_r.sum(0)
            for k in range(len(intent)):
                step_p = np.where(
                    np.abs(rem_p) >= kb.coarse_m, kb.coarse_m, np.where(np.abs(rem_p) >= kb.fine_m / 2, kb.fine_m, 0.0)
                ) * np.sign(rem_p)
                step_r = np.where(
                    np.abs(rem_r) >= kb.coarse_rad,
                    kb.coarse_rad,
                    np.where(np.abs(rem_r) >= kb.fine_rad / 2, kb.fine_rad, 0.0),
                ) * np.sign(rem_r)
                rem_p, rem_r = rem_p - step_p, rem_r - step_r
                out[k, sl.start : sl.start + 3] = R.T @ step_p
                out[k, sl.start + 3 : sl.start + 6] = R.T @ step_r
        return out

    def _master(self, intent, Rb, np_rng):
        """Intended deltas scaled by the mapping error, plus the change of an AR(1) tremor offset."""
        ma, out = self.master, np.array(intent, dtype=np.float64)
        scale, a = 1.0 + ma.scale_error, ma.tremor_corr
        innov = np.sqrt(1.0 - a * a)
        for i, sl in enumerate(self.env.action_slices()):
            R = Rb[i]
            for k in range(len(intent)):
                old = self.tremor[i].copy()
                self.tremor[i, :3] = a * old[:3] + innov * np_rng.normal(0.0, ma.tremor_m, 3)
                self.tremor[i, 3:] = a * old[3:] + innov * np_rng.normal(0.0, ma.tremor_rad, 3)
                d = self.tremor[i] - old
                out[k, sl.start : sl.start + 3] = intent[k, sl][:3] * scale + R.T @ d[:3]
                out[k, sl.start + 3 : sl.start + 6] = intent[k, sl][3:6] * scale + d[3:]
        return out

    # -- the call the actor makes ------------------------------------------------------
    def _recovered(self, view, violates) -> bool:
        # A take-over for a grasp or release about to go wrong ("imminent") holds, as a stall's
        # does, until the phase it took over in is done: handed back aligned over a grasp it had
        # not made, the policy that was about to crush the part went back to doing so.
        if self.reason == "tolerance" and not (self.hold_for_phase and self.phase_at_takeover is not None):
            # past the critical phase, or aligned and the proposal is fine now
            lateral = np.linalg.norm(self._lateral(view["error"], self._axis(view)))
            aligned = lateral <= 0.5 * self._tolerance(view) and not self._yaw_off(view, 0.5)
            return bool((not view["critical"]) or (aligned and not violates))
        if self.phase_at_takeover is not None:  # stall: the phase it took over in is done
            return bool(float(view["phase"]) > self.phase_at_takeover and not violates)
        return bool(self.progress[-1] > self.progress_at_takeover + 0.005 and not violates)

    def __call__(self, env_state, proposal_chunk, np_rng):
        proposal = np.asarray(proposal_chunk, dtype=np.float64)
        view, Rb, intent = jax.device_get(self._perceive(env_state))
        Rb, intent = np.asarray(Rb, dtype=np.float64), np.asarray(intent, dtype=np.float64)
        self.progress.append(float(view["progress"]))
        violates = self._violates(view, proposal, intent, Rb)
        self.last_takeover = None
        if not self.active:
            if violates:
                self.active, self.reason = True, "tolerance"
            elif self._stalled():
                self.active, self.reason = True, "stall"
            if self.active:
                self.hold, self.progress_at_takeover = 0, self.progress[-1]
                self.phase_at_takeover = float(view["phase"]) if "phase" in view else None
                self.hold_for_phase = (
                    self.takeover == "imminent"
                    and self.reason == "tolerance"
                    and self._grip_fails(view, proposal, intent)
                )
                self.last_takeover = self.reason
        elif (self.hold >= self.min_hold and self._recovered(view, violates)) or self.hold >= self.max_hold:
            self.active, self.reason = False, None
            self.progress = self.progress[-1:]
        if self.active:
            command = self._keyboard(intent, Rb) if self.interface == "keyboard" else self._master(intent, Rb, np_rng)
            self.hold += 1
        else:
            command = proposal
        if self.limits is not None:
            command = np.clip(command, *self.limits)
            intent = np.clip(intent, *self.limits)
        command = command.astype(np.float32)
        # What the operator meant this chunk to do (the intent, within the limits) while in
        # control: the same source as the demonstrations' clean labels (stream.task_io).
        self.last_intent = intent.astype(np.float32) if self.active else None
        self.records.append(
            {
                "step": len(self.records),
                "intervened": self.active,
                "reason": self.reason,
                "takeover": self.last_takeover is not None,
                "proposal": proposal.astype(np.float32),
                "executed": command[: self.executed_steps].copy(),
            }
        )
        return self.active, command
