"""Soak: the actor and the learner killed with SIGKILL at random points 30 times in a row, each restarted
with the same command; nothing committed is lost, no id is reused, versions never go back, no orphan stays.

The roles are tests/scripts/soak_roles.py (the real commit path, store, ingestion and publication;
stand-in contexts and updates). Kills are triggered by the roles' own events (a commit begun, a
policy published) plus a random delay, so the test is the same on a slow machine, only slower.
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


class _Role:
    def __init__(self, run_dir, role):
        env = dict(os.environ, PYTHONPATH=ROOT, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
        self.p = subprocess.Popen([sys.executable, "-m", "tests.scripts.soak_roles", role, run_dir], cwd=ROOT,
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines, self.events = [], threading.Semaphore(0)
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self):
        for line in self.p.stdout:
            self.lines.append(line)
            if line.startswith(("commit ", "published ")):
                self.events.release()

    def kill_after(self, events, delay):
        for _ in range(events):
            while not self.events.acquire(timeout=1.0):
                assert self.p.poll() is None, "".join(self.lines[-20:])
        time.sleep(delay)
        self.p.send_signal(signal.SIGKILL)
        self.p.wait()
        self._t.join(5)


def test_thirty_kills_in_a_row_lose_nothing(tmp_path):
    run_dir = str(tmp_path)
    ContextStore.create(os.path.join(run_dir, "contexts"), SHAPE, np.float32, capacity=1 << 14).close()
    rng = np.random.default_rng(1234)
    t0 = time.monotonic()
    roles = {"actor": _Role(run_dir, "actor"), "learner": _Role(run_dir, "learner")}
    said = []
    for i in range(KILLS):
        name = ("actor", "learner")[i % 2]
        r = roles[name]
        r.kill_after(int(rng.integers(1, 4)), float(rng.uniform(0.0, 0.05)))   # often mid-commit or mid-publish
        said += r.lines
        roles[name] = _Role(run_dir, name)
    for r in roles.values():
        r.kill_after(1, 0.0)
        said += r.lines
    elapsed = time.monotonic() - t0
    assert not [x for x in said if "Traceback" in x or "Error" in x], "".join(said[-40:])
    # Every committed episode is readable, and each of its ids still holds its own record.
    log = ExperienceLog(run_dir)
    episodes = log.indices()
    committed = {int(x.split()[1]) for x in said if x.startswith("committed ")}
    assert committed <= set(episodes) and len(episodes) >= KILLS // 4
    assert episodes == list(range(len(episodes)))                        # no index skipped or reused
    store = open_writer(os.path.join(run_dir, "contexts"), log)          # reclaims the last kill's orphans
    referenced = set()
    for e in episodes:
        ep = log.read(e)
        ids = np.append(ep["ctx_id"], ep["next_ctx_id"][-1])
        got = store.get(ids)                                             # hash-verified reads
        np.testing.assert_array_equal(got[:, 0, 0, :, 0, 0][:, 0], e * 1000 + np.arange(len(ids)))
        referenced |= set(ids.tolist())
    assert referenced == set(range(len(store)))                          # no orphan
    assert not [f for f in os.listdir(log.dir) if f.startswith(".tmp_")]
    store.close()
    # The actor never saw a policy version go back, although the learner resumed from older steps.
    seen = [tuple(map(int, x.split())) for x in open(os.path.join(run_dir, "actor_versions.log"))]
    assert seen and seen == sorted(seen)
    assert len({v[0] for v in seen}) > 1                                 # it lived through learner restarts
    print(f"soak: {KILLS} kills, {len(episodes)} episodes committed and readable, {len(store)} contexts, "
          f"{elapsed:.0f} s")
