"""Incremental Cartesian keyboard (Section III-D): keystrokes -> the Eq. 21 action u_t.

Each motion key adds a predefined increment along or about one axis of a
fixed task frame: coarse steps (1 mm, 1 deg) to approach, fine steps (0.1 mm,
0.1 deg) for the final alignment. Presses between two control steps add up;
``action()`` turns them into one u_t = [delta x (6), g (n_g)] in the layout of
robots/interface.py (Representation: base or tool frame), so a recorded
correction is exactly what a policy would have had to output. A press that
would exceed the per-step safety limits is not lost: the part over the limit
carries into the next step, so N presses always move N increments.

Key events arrive as GLFW key codes from the MuJoCo viewer
(``mujoco.viewer.launch_passive(..., key_callback=kb.key_callback)``, called
on the viewer's thread; events are queued and applied on the control thread)
or as key names from a scripted sequence (``parse_script``) for headless runs.

Layouts. The viewer binds every letter key to a rendering toggle, so the
default layout ("nav") uses the arrow / page keys for translation, the
numeric keypad for rotation and the insert/delete/home/end block for the
mode keys; the viewer leaves those alone. "letters" is a WASD-style layout for
keyboards without a keypad (each press also flips a viewer rendering flag).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .. import so3
from ..interface import Representation, SafetyLimits

# GLFW key codes (what mujoco.viewer passes to key_callback).
KEYCODES: dict[str, int] = {
    **{chr(c): c for c in range(ord("A"), ord("Z") + 1)},
    **{str(d): 48 + d for d in range(10)},
    **{f"KP_{d}": 320 + d for d in range(10)},
    "SPACE": 32,
    "APOSTROPHE": 39,
    "COMMA": 44,
    "MINUS": 45,
    "PERIOD": 46,
    "SLASH": 47,
    "SEMICOLON": 59,
    "EQUAL": 61,
    "LEFT_BRACKET": 91,
    "BACKSLASH": 92,
    "RIGHT_BRACKET": 93,
    "GRAVE": 96,
    "ESCAPE": 256,
    "ENTER": 257,
    "TAB": 258,
    "BACKSPACE": 259,
    "INSERT": 260,
    "DELETE": 261,
    "RIGHT": 262,
    "LEFT": 263,
    "DOWN": 264,
    "UP": 265,
    "PAGE_UP": 266,
    "PAGE_DOWN": 267,
    "HOME": 268,
    "END": 269,
    "KP_DECIMAL": 330,
    "KP_DIVIDE": 331,
    "KP_MULTIPLY": 332,
    "KP_SUBTRACT": 333,
    "KP_ADD": 334,
    "KP_ENTER": 335,
}
KEYNAMES = {v: k for k, v in KEYCODES.items()}

# Motion commands: (axis index into [x y z rx ry rz], sign).
MOTIONS = {
    f"{s}{a}": (i, 1.0 if s == "+" else -1.0) for i, a in enumerate(("x", "y", "z", "rx", "ry", "rz")) for s in "+-"
}
MODE_COMMANDS = ("gripper", "take_over", "hand_back", "toggle_fine")
COMMANDS = tuple(MOTIONS) + MODE_COMMANDS

LAYOUTS: dict[str, dict[str, str]] = {
    "nav": {
        "UP": "+x",
        "DOWN": "-x",
        "LEFT": "+y",
        "RIGHT": "-y",
        "PAGE_UP": "+z",
        "PAGE_DOWN": "-z",
        "KP_8": "+rx",
        "KP_2": "-rx",
        "KP_4": "+ry",
        "KP_6": "-ry",
        "KP_7": "+rz",
        "KP_9": "-rz",
        "HOME": "gripper",
        "INSERT": "take_over",
        "DELETE": "hand_back",
        "END": "toggle_fine",
    },
    "letters": {
        "W": "+x",
        "S": "-x",
        "A": "+y",
        "D": "-y",
        "R": "+z",
        "F": "-z",
        "Z": "+rx",
        "X": "-rx",
        "T": "+ry",
        "G": "-ry",
        "C": "+rz",
        "V": "-rz",
        "SPACE": "gripper",
        "I": "take_over",
        "O": "hand_back",
        "M": "toggle_fine",
    },
}


@dataclass(frozen=True)
class StepSizes:
    """Increments per keystroke: metres and radians, coarse and fine."""

    coarse_m: float = 1e-3
    fine_m: float = 1e-4
    coarse_rad: float = float(np.deg2rad(1.0))
    fine_rad: float = float(np.deg2rad(0.1))

    def check(self, limits: SafetyLimits) -> None:
        for name in ("coarse_m", "fine_m", "coarse_rad", "fine_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"step size {name} must be positive and finite, got {v}")
        if self.fine_m > self.coarse_m or self.fine_rad > self.coarse_rad:
            raise ValueError(f"fine steps must not exceed coarse steps, got {self}")
        # One press must be executable in one control step, else a single key would need clipping.
        if self.coarse_m > limits.max_translation or self.coarse_rad > limits.max_rotation:
            raise ValueError(
                f"coarse steps {self.coarse_m} m / {self.coarse_rad} rad exceed the per-step limits "
                f"{limits.max_translation} m / {limits.max_rotation} rad"
            )


def check_layout(layout: Mapping[str, str]) -> dict[int, str]:
    """Key name -> command map as key code -> command; raises on unknown keys or commands."""
    out = {}
    for key, cmd in layout.items():
        if key not in KEYCODES:
            raise ValueError(f"unknown key name {key!r}; known: {sorted(KEYCODES)}")
        if cmd not in COMMANDS:
            raise ValueError(f"unknown command {cmd!r} for key {key!r}; known: {list(COMMANDS)}")
        out[KEYCODES[key]] = cmd
    missing = set(COMMANDS) - set(out.values())
    if missing:
        raise ValueError(f"layout binds no key to {sorted(missing)}")
    return out


class KeyboardTeleop:
    """Keystrokes -> u_t. ``engaged`` is True between the take-over and hand-back keys.

    While not engaged, motion and gripper keys are ignored (counted in
    ``ignored``), so a stray press never moves the arm under the policy.
    ``always_engaged=True`` is for demonstrations with no policy at all.
    """

    def __init__(
        self,
        rep: Representation = Representation(),
        *,
        steps: StepSizes = StepSizes(),
        limits: SafetyLimits = SafetyLimits(),
        layout: str | Mapping[str, str] = "nav",
        task_R=None,
        always_engaged: bool = False,
    ):
        if isinstance(layout, str):
            if layout not in LAYOUTS:
                raise ValueError(f"unknown layout {layout!r}; known: {sorted(LAYOUTS)}")
            layout = LAYOUTS[layout]
        self.rep, self.steps, self.limits = rep, steps, limits
        steps.check(limits)
        self.bindings = check_layout(layout)
        self.layout = dict(layout)
        # Task frame axes in the arm base frame (columns); identity = the base axes.
        R = np.eye(3) if task_R is None else np.asarray(task_R, float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("task_R must be a 3x3 rotation matrix")
        self.task_R = R
        self.always_engaged = always_engaged
        self.engaged = always_engaged
        self.fine = False
        self.gripper = np.zeros(rep.n_gripper)
        self.ignored = 0
        self._queue: list[int] = []
        self._lock = threading.Lock()
        self._dp = np.zeros(3)  # pending translation, base axes
        self._R = np.eye(3)  # pending rotation, applied on the left (base axes)
        self.events: list[str] = []  # take_over / hand_back since the last drain_events()

    # -- input ----------------------------------------------------------------
    def key_callback(self, keycode: int) -> None:
        """For mujoco.viewer: queue a key code. Keys outside the layout are the viewer's, so ignored."""
        if keycode in self.bindings:
            with self._lock:
                self._queue.append(keycode)

    def press(self, *names: str) -> None:
        """Scripted presses by key name (unknown or unbound names raise)."""
        codes = []
        for n in names:
            if n not in KEYCODES:
                raise ValueError(f"unknown key name {n!r}; known: {sorted(KEYCODES)}")
            if KEYCODES[n] not in self.bindings:
                raise ValueError(f"key {n!r} is not bound in this layout; bound: {sorted(self.layout)}")
            codes.append(KEYCODES[n])
        with self._lock:
            self._queue.extend(codes)

    def press_command(self, *commands: str) -> None:
        """Scripted presses by command name (e.g. "+x"), through whatever key the layout binds."""
        inv = {c: k for k, c in self.layout.items()}
        for c in commands:
            if c not in inv:
                raise ValueError(f"unknown command {c!r}; known: {list(COMMANDS)}")
        self.press(*(inv[c] for c in commands))

    # -- state changes ------------------------------------------------------------
    def take_over(self, gripper=None) -> None:
        """Operator takes control; the gripper command starts at the given (measured/last) value, no jump."""
        if gripper is not None:
            g = np.broadcast_to(np.asarray(gripper, float), (self.rep.n_gripper,))
            if not np.all(np.isfinite(g)):
                raise ValueError(f"gripper reading is not finite: {g}")
            self.gripper = np.clip(g, 0.0, 1.0).copy()
        if not self.engaged:
            self.events.append("take_over")
        self.engaged = True

    def hand_back(self) -> None:
        if self.always_engaged:
            return
        if self.engaged:
            self.events.append("hand_back")
        self.engaged = False
        self._dp[:], self._R = 0.0, np.eye(3)  # a correction does not outlive its take-over

    def sync(self, u_executed) -> None:
        """While the policy drives, track its gripper command so a take-over starts from it."""
        if not self.engaged:
            g = np.asarray(u_executed, float)[6:]
            if g.shape == self.gripper.shape and np.all(np.isfinite(g)):
                self.gripper = np.clip(g, 0.0, 1.0)

    def drain_events(self) -> list[str]:
        ev, self.events = self.events, []
        return ev

    def _apply(self, cmd: str) -> None:
        if cmd == "take_over":
            self.take_over()
        elif cmd == "hand_back":
            self.hand_back()
        elif cmd == "toggle_fine":
            self.fine = not self.fine
        elif not self.engaged:
            self.ignored += 1
        elif cmd == "gripper":
            # toggles between open and closed; a partly closed hand counts as closed
            self.gripper = np.where(self.gripper >= 0.5, 0.0, 1.0)
        else:
            axis, sign = MOTIONS[cmd]
            s = self.steps
            if axis < 3:
                e = np.zeros(3)
                e[axis] = sign * (s.fine_m if self.fine else s.coarse_m)
                self._dp = self._dp + self.task_R @ e
            else:
                w = np.zeros(3)
                w[axis - 3] = sign * (s.fine_rad if self.fine else s.coarse_rad)
                self._R = so3.exp(self.task_R @ w) @ self._R

    def poll(self) -> None:
        """Apply queued key events (called by action(); exposed for UIs that show the mode)."""
        with self._lock:
            q, self._queue = self._queue, []
        for code in q:
            self._apply(self.bindings[code])

    # -- output -------------------------------------------------------------------
    @property
    def pending(self) -> np.ndarray:
        """Motion still to be emitted, [dp; dr] in base axes."""
        return np.concatenate([self._dp, so3.log(self._R)])

    def action(self, R_tcp=None) -> np.ndarray:
        """u_t for this control step, or zeros-with-gripper (hold) when nothing was pressed.

        ``R_tcp`` (TCP rotation in the base frame, now) is needed only for
        ``Representation(frame="tool")``, whose deltas are in the TCP axes.
        """
        self.poll()
        L = self.limits
        dp, dr = self._dp.copy(), so3.log(self._R)
        n, m = np.linalg.norm(dp), np.linalg.norm(dr)
        if n > L.max_translation:
            dp *= L.max_translation / n
        if m > L.max_rotation:
            dr *= L.max_rotation / m
        # carry the remainder (same axis, so the rotations commute)
        self._dp = self._dp - dp
        self._R = self._R @ so3.exp(-dr)
        if self.rep.frame == "tool":
            if R_tcp is None:
                raise ValueError("a tool-frame representation needs the TCP rotation R_tcp")
            Rt = np.asarray(R_tcp, float).T
            dp, dr = Rt @ dp, Rt @ dr
        return np.concatenate([dp, dr, self.gripper])


def parse_script(text: str) -> list[list[str]]:
    """A scripted key sequence: one entry per control step.

    Steps are separated by commas; keys pressed in the same step are joined
    by "+"; "KEY*n" repeats a step n times; "_" is a step with no key.
    Example: "INSERT,UP*10,END,DOWN*3+PAGE_UP,_*5,DELETE".
    """
    steps: list[list[str]] = []
    for tok in (t.strip() for t in text.split(",")):
        if not tok:
            continue
        body, _, rep = tok.partition("*")
        try:
            n = int(rep) if rep else 1
        except ValueError:
            raise ValueError(f"bad repeat count in {tok!r}") from None
        if n < 0:
            raise ValueError(f"negative repeat count in {tok!r}")
        keys = [] if body.strip() == "_" else [k.strip().upper() for k in body.split("+")]
        for k in keys:
            if k not in KEYCODES:
                raise ValueError(f"unknown key name {k!r} in {tok!r}; known: {sorted(KEYCODES)}")
        steps.extend([list(keys) for _ in range(n)])
    return steps


class ScriptedKeys:
    """Feeds a parsed script to a KeyboardTeleop one control step at a time (headless runs, tests)."""

    def __init__(self, kb: KeyboardTeleop, script: str | Sequence[Iterable[str]]):
        self.kb = kb
        self.steps = parse_script(script) if isinstance(script, str) else [list(s) for s in script]
        self.t = 0

    @property
    def done(self) -> bool:
        return self.t >= len(self.steps)

    def step(self) -> None:
        """Press this step's keys (nothing once the script is over)."""
        if not self.done:
            self.kb.press(*self.steps[self.t])
            self.t += 1
