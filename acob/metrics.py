"""Evaluation and training metrics exactly as the paper defines them (Section IV-A, Fig. 7).

Per episode: autonomous success (completed with no intervention), completion
(including assisted), intervention count (corrected low-level action steps) and
intervention rate (their fraction of the episode's low-level steps); effective
success = completion minus intervention rate. Each also as a 20-episode
rolling mean. Success rates carry a two-sided Wilson 95% interval.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["wilson_interval", "mcnemar_p", "paired_counts", "episode_metrics", "rolling_mean", "training_curves"]


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Two-sided Wilson score interval for a binomial proportion."""
    if trials <= 0:
        raise ValueError(f"trials must be positive, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # At k = 0 or k = n the bound is exactly 0 or 1; rounding must not put it past the estimate.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def paired_counts(before, after) -> tuple[int, int]:
    """Discordant pairs of two evaluations on the same resets: (trials only ``after`` succeeded,
    trials only ``before`` succeeded)."""
    b, a = np.asarray(before, bool), np.asarray(after, bool)
    if b.shape != a.shape or b.ndim != 1:
        raise ValueError(f"paired evaluations need equal 1-D success lists, got shapes {b.shape} and {a.shape}")
    return int(np.sum(a & ~b)), int(np.sum(b & ~a))


def mcnemar_p(before, after) -> float:
    """Exact one-sided McNemar test that ``after`` succeeds more often than ``before`` on the same
    trials: with n01 trials won only by ``after`` and n10 only by ``before``, the probability of
    at least n01 wins in n01 + n10 fair coin flips (the concordant trials carry no information).
    1.0 when no trial differs."""
    gained, lost = paired_counts(before, after)
    n = gained + lost
    if n == 0:
        return 1.0
    return float(sum(math.comb(n, k) for k in range(gained, n + 1)) / 2.0**n)


def episode_metrics(success: bool, intervention_steps: int, low_level_steps: int) -> dict:
    if low_level_steps <= 0:
        raise ValueError(f"an episode has at least one low-level step, got {low_level_steps}")
    rate = intervention_steps / low_level_steps
    autonomous = float(success and intervention_steps == 0)
    return {
        "autonomous_success": autonomous,
        "completion": float(success),
        "interventions": intervention_steps,
        "intervention_rate": rate,
        "effective_success": float(success) - rate,
    }


def rolling_mean(x, window: int = 20) -> np.ndarray:
    """Mean over the last ``window`` episodes (fewer at the start)."""
    x = np.asarray(x, np.float64)
    c = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def training_curves(episodes: list[dict], window: int = 20) -> dict[str, np.ndarray]:
    """The four training-dynamics series (+ cumulative interventions) from per-episode metrics."""
    keys = ("autonomous_success", "effective_success", "intervention_rate")
    out = {k: np.asarray([e[k] for e in episodes], np.float64) for k in keys + ("interventions",)}
    out["cumulative_interventions"] = np.cumsum(out["interventions"])
    for k in keys:
        out[f"{k}_rolling"] = rolling_mean(out[k], window)
    return out
