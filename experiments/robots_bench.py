"""Wall time per summed robot minute at N simulated robots per actor (issue 28's measurement).

For each N, on copies of one prepared Stage-II run directory (``experiments.train`` with
``--robot_minutes=0``: its Stage I, preloaded demonstrations and run file):
- the actor alone: the Stage-I policy published once, no learner (and no lockstep), ``episodes``
  episodes;
- the whole Stage-II loop: actor and learner threads in lockstep at ``updates_per_robot_s``,
  as ``experiments.train`` runs them; the learner's share is its time in CTA cycles over the
  loop's wall time.
A first pass at each N compiles (batched inference, the robots' step program; in the loop, until
the learner has warmed up and is updating); then the timed pass, less the actor's setup (loading
the run, building each robot's env), timed apart. Figures are seconds of wall time per robot
minute summed over robots.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time

from acob.atomic import atomic_write
from acob.lora import to_pure
from stream.buffers import ExperienceLog
from stream.launch import actor_main, learner_main, load_run
from stream.layout import RunLayout
from stream.learner_loop import robot_steps_of
from stream.policy import FileTransport, PolicyPublisher
from stream.task_io import preloaded_episodes

__all__ = ["bench_robots"]


def _robot_minutes(run_dir: str, first: int) -> float:
    """Robot minutes of the episodes committed from index ``first`` on, counted as the pacing counts them."""
    sc, log = load_run(run_dir).stream, ExperienceLog(run_dir)
    return sum(robot_steps_of(i, log.read(i), sc) for i in log.indices() if i >= first) / sc.control_hz / 60.0


def _copy(stream_dir: str, dst: str) -> str:
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(stream_dir, dst, ignore=shutil.ignore_patterns("policy", "checkpoints", "learner_ready"))
    return dst


def _set_stream(run_dir: str, **fields) -> None:
    """Overrides StreamConfig fields in a bench copy's run file."""
    path = RunLayout(run_dir).run_json
    with open(path) as f:
        spec = json.load(f)
    spec["stream"].update(fields)
    atomic_write(path, json.dumps(spec, indent=1).encode())


def _actor_alone(run_dir: str, n: int, episodes: int) -> dict:
    # No learner here: lockstep off, or the actor would wait for a learner that never comes once
    # the committed episodes could start one.
    _set_stream(run_dir, lockstep=False)
    r = load_run(run_dir)
    pub = PolicyPublisher(FileTransport(RunLayout(run_dir).policy), dtype=r.graphs.model.dtype)
    pub.publish(0, to_pure(r.il.lora["expert"]), block=True)
    pub.close()
    actor_main(run_dir, episodes=n, num_robots=n, log=lambda s: None)  # compiles
    wall, minutes, phases = _timed(run_dir, n, episodes)
    return {"wall_s": wall, "robot_minutes": minutes, "s_per_robot_minute": wall / minutes, **phases}


def _timed(run_dir: str, n: int, episodes: int) -> tuple[float, float, dict]:
    """(wall s of ``episodes`` episodes at ``n`` robots less the actor's setup, their robot minutes,
    {"phase_s_per_robot_minute": {phase: s}}: where the actor's time went, stream.actor_loop.PHASES)."""
    t0 = time.perf_counter()
    actor_main(run_dir, episodes=0, num_robots=n, log=lambda s: None)  # the setup alone
    setup = time.perf_counter() - t0
    first = ExperienceLog(run_dir).next_index()
    phase_s: dict[str, float] = {}
    t0 = time.perf_counter()
    actor_main(run_dir, episodes=episodes, num_robots=n, log=lambda s: None, phase_s=phase_s)
    wall, minutes = time.perf_counter() - t0 - setup, _robot_minutes(run_dir, first)
    return wall, minutes, {"phase_s_per_robot_minute": {k: v / minutes for k, v in phase_s.items()}}


def _whole_loop(run_dir: str, n: int, episodes: int, lag: int = 0, max_warmup_passes: int = 20) -> dict:
    if lag:  # pipelined lockstep (StreamConfig.lockstep_lag): the roles overlap, lag episodes apart
        _set_stream(run_dir, lockstep_lag=int(lag))
    stop, box = threading.Event(), {"cycles": 0, "busy": 0.0}

    def on_metrics(step, m):  # per CTA cycle: the learner's time in it
        box["cycles"] += 1
        box["busy"] += float(m["cycle_s"])

    def learner():
        learner_main(run_dir, stop=stop, log=lambda s: None, on_metrics=on_metrics)

    th = threading.Thread(target=learner, daemon=True)
    th.start()
    try:
        for _ in range(max_warmup_passes):  # compiles both roles; the learner needs |R|, |C| >= B first
            actor_main(run_dir, episodes=n, num_robots=n, log=lambda s: None)
            if os.path.exists(RunLayout(run_dir).learner_ready) and box.get("cycles", 0) > 1:
                break
        else:
            raise RuntimeError(
                f"bench_robots: the learner in {run_dir} was not updating after "
                f"{max_warmup_passes} passes of {n} episodes"
            )
        c0, b0 = box["cycles"], box["busy"]
        wall, minutes, phases = _timed(run_dir, n, episodes)
        c1, busy = box["cycles"], box["busy"] - b0  # the timed pass's cycles only
    finally:
        stop.set()
        th.join()
    return {
        "wall_s": wall,
        "robot_minutes": minutes,
        "s_per_robot_minute": wall / minutes,
        "cta_cycles": c1 - c0,
        "learner_share": min(busy / max(wall, 1e-9), 1.0),
        "lockstep_lag": int(lag),
        **phases,
    }


def bench_robots(
    stream_dir: str,
    robots=(1, 2, 4, 8),
    *,
    episodes_per_robot: int = 2,
    work: str | None = None,
    loop: bool = True,
    lag_per_robot: int = 0,
    log=print,
    on_row=None,
) -> dict:
    """{N: {"actor": {...}, "loop": {...}}} for each N of ``robots`` (see the module docstring);
    ``stream_dir``: a prepared run's stream directory, copied per N and phase under ``work``.
    ``on_row(rows)`` is called with the rows so far after each N (a cut run keeps its rows).
    ``lag_per_robot``: the loop runs pipelined lockstep with a lag of that many episodes per robot."""
    if not os.path.exists(RunLayout(stream_dir).run_json):
        raise FileNotFoundError(f"{stream_dir}: no run.json (prepare it with experiments.train --robot_minutes=0)")
    if preloaded_episodes(stream_dir) != len(ExperienceLog(stream_dir).indices()):
        raise ValueError(f"{stream_dir} holds Stage-II episodes already; prepare a fresh one")
    work = work or stream_dir.rstrip("/") + "_bench"
    out = {}
    for n in robots:
        episodes = max(n * episodes_per_robot, n)
        row = {"actor": _actor_alone(_copy(stream_dir, os.path.join(work, f"actor_{n}")), n, episodes)}
        if loop:
            row["loop"] = _whole_loop(
                _copy(stream_dir, os.path.join(work, f"loop_{n}")), n, episodes, lag_per_robot * n
            )
        out[n] = row
        if on_row is not None:
            on_row(dict(out))
        log(
            f"bench_robots: N={n}: actor {row['actor']['s_per_robot_minute']:.1f} s per robot minute"
            + (
                f", whole loop {row['loop']['s_per_robot_minute']:.1f} (learner share "
                f"{row['loop']['learner_share']:.2f})"
                if loop
                else ""
            )
            + "; actor phases, s per robot minute: "
            + ", ".join(f"{k} {v:.2f}" for k, v in row["actor"]["phase_s_per_robot_minute"].items())
        )
    return out
