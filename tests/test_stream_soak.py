"""Soak: the actor and the learner killed with SIGKILL at random points 30 times in a row, each restarted
from the start; nothing committed is lost, no id is reused, versions never go back, no orphan stays.

The roles are tests/scripts/soak_roles.py (the real commit path, store, ingestion and publication;
stand-in contexts and updates), forked from one pre-imported launcher so that a restart is cheap.
Kills are triggered by the roles' own events (a commit begun, a policy published) plus a random
delay, so the test is the same on a slow machine, only slower.
"""

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from stream.buffers import ExperienceLog, open_writer
from stream.context_store import ContextStore
from tests.scripts.soak_roles import SHAPE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KILLS = 30


class _Launcher:
    def __init__(self, run_dir):
        env = dict(os.environ, PYTHONPATH=ROOT, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
        self.p = subprocess.Popen(
            [sys.executable, "-m", "tests.scripts.soak_roles", "serve", run_dir],
            cwd=ROOT,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.events = {r: threading.Semaphore(0) for r in ("actor", "learner")}
        self._started = {r: threading.Semaphore(0) for r in ("actor", "learner")}
        self._pid: dict[str, int] = {}
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self):
        for line in self.p.stdout:
            self.lines.append(line)
            words = line.split()
            if len(words) == 3 and words[0] == "started":
                self._pid[words[1]] = int(words[2])
                self._started[words[1]].release()
            elif len(words) >= 2 and words[0] in self.events and words[1] in ("commit", "published"):
                self.events[words[0]].release()

    def start(self, role):
        self.events[role] = threading.Semaphore(0)
        self.p.stdin.write(f"start {role}\n")
        self.p.stdin.flush()
        assert self._started[role].acquire(timeout=120), "".join(self.lines[-20:])

    def kill_after(self, role, events, delay):
        pid = self._pid[role]
        for _ in range(events):
            while not self.events[role].acquire(timeout=1.0):
                assert _alive(pid) and self.p.poll() is None, f"{role} died:\n" + "".join(self.lines[-20:])
        time.sleep(delay)
        os.kill(pid, signal.SIGKILL)
        while _alive(pid):  # the launcher reaps it (SIGCHLD ignored)
            time.sleep(0.005)

    def close(self):
        self.p.stdin.close()
        self.p.wait(timeout=60)
        self._t.join(5)


def _alive(pid):
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False


def test_thirty_kills_in_a_row_lose_nothing(tmp_path):
    run_dir = str(tmp_path)
    ContextStore.create(os.path.join(run_dir, "contexts"), SHAPE, np.float32, capacity=1 << 14).close()
    rng = np.random.default_rng(1234)
    t0 = time.monotonic()
    launcher = _Launcher(run_dir)
    for role in ("actor", "learner"):
        launcher.start(role)
    sure = 0  # episodes certainly committed: an actor killed after its k-th "commit" event finished k - 1
    for i in range(KILLS):
        role = ("actor", "learner")[i % 2]
        k = int(rng.integers(1, 4))
        sure += (k - 1) if role == "actor" else 0
        launcher.kill_after(role, k, float(rng.uniform(0.0, 0.02)))  # often mid-commit or mid-publication
        launcher.start(role)
    for role in ("actor", "learner"):
        launcher.kill_after(role, 1, 0.0)
    launcher.close()
    elapsed = time.monotonic() - t0
    said = launcher.lines
    assert not [x for x in said if "Traceback" in x or "Error" in x], "".join(said[-40:])
    # Every committed episode is readable, and each of its ids still holds its own record.
    log = ExperienceLog(run_dir)
    episodes = log.indices()
    committed = {int(x.split()[2]) for x in said if x.startswith("actor committed ")}
    assert committed <= set(episodes) and len(episodes) >= sure > 0
    assert episodes == list(range(len(episodes)))  # no index skipped or reused
    store = open_writer(os.path.join(run_dir, "contexts"), log)  # reclaims the last kill's orphans
    referenced = set()
    for e in episodes:
        ep = log.read(e)
        ids = np.append(ep["ctx_id"], ep["next_ctx_id"][-1])
        got = store.get(ids)  # hash-verified reads
        np.testing.assert_array_equal(got[:, 0, 0, 0, 0, 0], e * 1000 + np.arange(len(ids)))
        referenced |= set(ids.tolist())
    assert referenced == set(range(len(store)))  # no orphan
    assert not [f for f in os.listdir(log.dir) if f.startswith(".tmp_")]
    store.close()
    # The actor never saw a policy version go back, although the learner resumed from older steps.
    seen = [tuple(map(int, x.split())) for x in open(os.path.join(run_dir, "actor_versions.log"))]
    assert seen and seen == sorted(seen)
    assert len({v[0] for v in seen}) > 1  # it lived through learner restarts
    kills = sum(1 for x in said if x.startswith("started "))
    print(
        f"soak: {KILLS + 2} kills of {kills} role processes, {len(episodes)} episodes committed and readable, "
        f"{len(store)} contexts, {elapsed:.0f} s"
    )
