"""Actor and learner as separate OS processes: kill -9 either at random points, restart, lose nothing."""

import os
import re
import time

import numpy as np

from stream.buffers import ExperienceLog
from stream.context_store import ContextStore
from tests.procs import Proc, tiny_reach_run


def test_kill_9_and_restart_loses_no_committed_transition(tmp_path):
    run_dir = str(tmp_path / "run")
    tiny_reach_run(run_dir)
    rng = np.random.default_rng(0)
    learner = Proc(run_dir, "learner")
    actor1 = Proc(run_dir, "actor", "--episodes=60")
    actor1.read_until(r"actor: episode (\d+)", 120)
    time.sleep(float(rng.uniform(0.0, 0.5)))
    actor1.kill()  # mid-episode or mid-commit
    actor2 = Proc(run_dir, "actor", "--episodes=40")
    # Let the learner get past a checkpoint, then kill it at a random moment.
    learner.read_until(r"critic warm-up done", 240)
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    deadline = time.time() + 400

    def saved():
        return sorted(int(d) for d in os.listdir(ckpt_dir) if d.isdigit() and os.path.isdir(os.path.join(ckpt_dir, d)))

    while not saved():
        assert learner.p.poll() is None, "learner died before its first checkpoint:\n" + learner.tail()
        assert time.time() < deadline, "no checkpoint within 400 s of the warm-up:\n" + learner.tail()
        time.sleep(0.2)
    time.sleep(float(rng.uniform(0.0, 1.0)))
    learner.kill()
    before = saved()
    learner = Proc(run_dir, "learner", "--max_cycles=6")
    m = learner.read_until(r"learner: rebuilt R \((\d+) transitions, (\d+) episodes\)", 180)
    r = learner.read_until(r"resumed from checkpoint at update (\d+)", 60)
    assert int(r.group(1)) >= before[-1] - 4  # the newest complete checkpoint (an in-flight one may be cut)
    assert learner.wait(timeout=240) == 0, learner.tail(20)
    actor2.kill()
    # Every episode an actor reported as committed is on disk, whole, with readable contexts.
    committed = {int(x) for x in re.findall(r"actor: episode (\d+)", "".join(actor1.lines + actor2.lines))}
    log = ExperienceLog(run_dir)
    on_disk = set(log.indices())
    assert committed and committed <= on_disk
    store = ContextStore.open(os.path.join(run_dir, "contexts"), writable=False)
    total = 0
    for i in sorted(on_disk):
        ep = log.read(i)
        store.get(np.concatenate([ep["ctx_id"], ep["next_ctx_id"]]))  # raises if any id is missing
        total += len(ep["ctx_id"])
    # The restarted learner rebuilt R from exactly what is on disk at its start (a prefix of the final set).
    assert m is not None and 0 < int(m.group(1)) <= total
    assert not [f for f in os.listdir(log.dir) if f.startswith("ep_") and not f.endswith(".npz")]
