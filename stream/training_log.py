"""Per-episode training metrics of a Stage-II run (Section IV-A), read from its committed experience.

``stage2_episodes(stream_dir)``: one row per committed Stage-II episode, in commit order
(demonstrations placed in the buffers are not robot time and are left out): robot minutes so far,
autonomous and effective success, interventions and their rate, take-overs by reason, the robot
and the policy versions it acted with, the operator's completion so far, and rolling means.
"""

from __future__ import annotations

import numpy as np

from acob.metrics import episode_metrics, rolling_mean
from stream.buffers import TAKEOVER_REASONS, ExperienceLog
from stream.task_io import preloaded_episodes

__all__ = ["committed_robot_minutes", "stage2_episodes"]

_KEYS = ("n_exec", "intervened", "success", "takeover", "robot", "policy_step")


def stage2_episodes(stream_dir: str, control_hz: float = 15.0, window: int = 20) -> list[dict]:
    """Per-episode training metrics from the committed experience, in commit order."""
    log = ExperienceLog(stream_dir)
    rows, minutes, cumulative, completed = [], 0.0, 0, 0
    for i in log.indices()[preloaded_episodes(stream_dir) :]:
        z = log.read(i, keys=_KEYS)
        intervened, success = z["intervened"], bool(z["success"][0] > 0)
        n_exec = z.get("n_exec", np.full(len(intervened), 1.0))
        takeover = z.get("takeover", np.zeros(len(intervened)))
        # Which robot ran it and the policy versions its decisions came from (-1: not recorded).
        robot = int(z["robot"][0]) if "robot" in z else -1
        steps = z.get("policy_step", np.full(1, -1))
        low = int(n_exec.sum())
        corrected = int((n_exec * (intervened > 0)).sum())
        minutes += low / control_hz / 60.0
        cumulative += corrected
        m = episode_metrics(success, corrected, low)
        completed += success
        reasons = {f"takeovers_{r}": int(np.sum(takeover == k + 1)) for k, r in enumerate(TAKEOVER_REASONS)}
        # operator_completion: share of the Stage-II episodes so far that ended in success, assisted or not.
        rows.append(
            {
                "episode": len(rows),
                "robot": robot,
                "policy_step_first": int(steps[0]),
                "policy_step_last": int(steps[-1]),
                "robot_minutes": minutes,
                "low_level_steps": low,
                **m,
                **reasons,
                "cumulative_interventions": cumulative,
                "operator_completion": completed / (len(rows) + 1),
            }
        )
    for key in ("autonomous_success", "effective_success", "intervention_rate"):
        roll = rolling_mean([r[key] for r in rows], window) if rows else []
        for r, v in zip(rows, roll):
            r[f"{key}_rolling"] = float(v)
    return rows


def committed_robot_minutes(stream_dir: str) -> float:
    """Summed robot minutes of the run's committed Stage-II episodes."""
    rows = stage2_episodes(stream_dir)
    return rows[-1]["robot_minutes"] if rows else 0.0
