"""Per-episode training metrics of a Stage-II run (Section IV-A), read from its committed experience.

``stage2_episodes(stream_dir)``: one row per committed Stage-II episode, in commit order
(demonstrations placed in the buffers are not robot time and are left out): robot minutes so far,
autonomous and effective success, interventions and their rate, take-overs by reason, the robot
and the policy versions it acted with, the operator's completion so far, and rolling means.
"""

from __future__ import annotations

import numpy as np

from acob.metrics import episode_metrics
from stream.buffers import TAKEOVER_REASONS, ExperienceLog
from stream.task_io import preloaded_episodes

__all__ = ["Stage2Rows", "committed_robot_minutes", "stage2_episodes"]

_KEYS = ("n_exec", "intervened", "success", "takeover", "robot", "policy_step")


class Stage2Rows:
    """``stage2_episodes`` kept up to date as episodes commit: ``update()`` reads only the episodes
    committed since its last call (a run's log rebuilt after every episode would read every
    episode again each time: quadratic in a long many-robot run) and returns all rows so far."""

    def __init__(self, stream_dir: str, control_hz: float = 15.0, window: int = 20):
        self._dir, self._hz, self._window = stream_dir, control_hz, window
        self._log: ExperienceLog | None = None  # opened at the first update: the run may not exist yet
        self._skip = -1  # how many first episodes are preloaded demonstrations (not robot time)
        self._reset()

    def _reset(self) -> None:
        self.rows: list[dict] = []
        self._minutes, self._cumulative, self._completed = 0.0, 0, 0

    def update(self) -> list[dict]:
        self._log = self._log or ExperienceLog(self._dir)
        skip = preloaded_episodes(self._dir)
        if skip != self._skip:  # preloading ended since the last call: the rows start later
            self._skip = skip
            self._reset()
        # Episodes commit in index order: the rows so far are the first ones after the preloaded.
        new = self._log.indices()[self._skip + len(self.rows) :]
        first = len(self.rows)
        for i in new:
            self.rows.append(self._row(self._log.read(i, keys=_KEYS)))
        if new:
            self._roll(first)
        return self.rows

    def _row(self, z: dict) -> dict:
        intervened, success = z["intervened"], bool(z["success"][0] > 0)
        n_exec = z.get("n_exec", np.full(len(intervened), 1.0))
        takeover = z.get("takeover", np.zeros(len(intervened)))
        # Which robot ran it and the policy versions its decisions came from (-1: not recorded).
        robot = int(z["robot"][0]) if "robot" in z else -1
        steps = z.get("policy_step", np.full(1, -1))
        low = int(n_exec.sum())
        corrected = int((n_exec * (intervened > 0)).sum())
        self._minutes += low / self._hz / 60.0
        self._cumulative += corrected
        self._completed += success
        reasons = {f"takeovers_{r}": int(np.sum(takeover == k + 1)) for k, r in enumerate(TAKEOVER_REASONS)}
        # operator_completion: share of the Stage-II episodes so far that ended in success, assisted or not.
        return {
            "episode": len(self.rows),
            "robot": robot,
            "policy_step_first": int(steps[0]),
            "policy_step_last": int(steps[-1]),
            "robot_minutes": self._minutes,
            "low_level_steps": low,
            **episode_metrics(success, corrected, low),
            **reasons,
            "cumulative_interventions": self._cumulative,
            "operator_completion": self._completed / (len(self.rows) + 1),
        }

    def _roll(self, first: int) -> None:
        """Rolling means of the rows from ``first`` on: each the mean of its own window (the last
        ``window`` rows, fewer at the start), so a row's value does not depend on when it was read."""
        lo = max(first + 1 - self._window, 0)  # the oldest row a new row's window reaches
        for key in ("autonomous_success", "effective_success", "intervention_rate"):
            vals = np.asarray([r[key] for r in self.rows[lo:]], np.float64)
            for j in range(first, len(self.rows)):
                self.rows[j][f"{key}_rolling"] = float(vals[max(j + 1 - self._window, 0) - lo : j + 1 - lo].mean())


def stage2_episodes(stream_dir: str, control_hz: float = 15.0, window: int = 20) -> list[dict]:
    """Per-episode training metrics from the committed experience, in commit order."""
    return Stage2Rows(stream_dir, control_hz, window).update()


def committed_robot_minutes(stream_dir: str) -> float:
    """Summed robot minutes of the run's committed Stage-II episodes."""
    rows = stage2_episodes(stream_dir)
    return rows[-1]["robot_minutes"] if rows else 0.0
