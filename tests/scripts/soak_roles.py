"""The two roles of the soak test (tests/test_stream_soak.py), without models: the commit path,
the store, ingestion and publication are the real ones; contexts and updates are stand-ins.

    python -m tests.scripts.soak_roles serve RUN_DIR

``serve`` imports everything once and then, for each line ``start actor`` / ``start learner``
on stdin, forks a process that runs that role from the start (a restart then costs
milliseconds, not a Python and JAX start-up; the parent never initialises a JAX backend, so
forking is safe) and prints ``started ROLE PID``. The roles run until they are killed:
the actor commits episodes, the learner ingests, reads contexts and publishes. Each of their
lines starts with the role's name and is an event the test may kill on.

Each actor context encodes (episode index, step) in its first value, so a reader can tell that
an id still holds the episode's own record.
"""

import os
import signal
import sys

import numpy as np

from acob.atomic import atomic_write
from stream.buffers import EpisodeSteps, ExperienceLog, ReplayBuffer, commit_episode, open_writer
from stream.context_store import ContextStore
from stream.policy import FileTransport, PolicyPublisher, PolicySubscriber

SHAPE = (2, 1, 4, 1, 8)  # the codec's record: k/v, depth, positions, kv heads, head dim
H, D, T = 2, 3, 4  # chunk, action dims, decisions per episode


class _Codec:
    """Records as they are (the real ContextCodec needs a model config; the store does not care)."""

    record_shape = SHAPE

    def encode(self, k, v, mask):
        return np.moveaxis(np.stack([k, v], 0), 2, 0).astype(np.float32), mask  # [T+1, 2, L, Tp, Hkv, Dh]


def _line(text):
    os.write(1, (text + "\n").encode())  # one write per line: the roles share the launcher's stdout pipe


def _say(role):
    return lambda s: _line(f"{role} {s}")


def actor(run_dir):
    say = _say("actor")
    log = ExperienceLog(run_dir)
    store = open_writer(os.path.join(run_dir, "contexts"), log, say=say)
    sub = PolicySubscriber(
        FileTransport(os.path.join(run_dir, "policy")), place=lambda p: p, poll_s=0.01, log=lambda s: None
    )
    versions = open(os.path.join(run_dir, "actor_versions.log"), "a")
    rng = np.random.default_rng(os.getpid())
    while True:
        e = log.next_index()
        active = sub.active()
        if active is not None:
            versions.write(f"{active[0].epoch} {active[0].step}\n")
            versions.flush()
            os.fsync(versions.fileno())
        k = rng.normal(size=(SHAPE[1], T + 1) + SHAPE[2:]).astype(np.float32)
        k[0, :, 0, 0, 0] = e * 1000 + np.arange(T + 1)  # (episode, step): whose record this is
        a = rng.normal(size=(T, H, D)).astype(np.float32)
        steps = EpisodeSteps(
            a_exec=a,
            a_prop=a,
            intervened=np.zeros(T, np.float32),
            rewards=np.zeros((T, 1), np.float32),
            done=(np.arange(T) == T - 1).astype(np.float32),
        )
        say(f"commit {e}")
        idx = commit_episode(
            log,
            store,
            _Codec(),
            contexts=(k, k + 1, np.ones((T + 1, SHAPE[2]), bool)),
            steps=steps,
            observations={"feat": np.zeros((T + 1, 2), np.float32), "state": np.zeros((T + 1, 2), np.float32)},
            success=True,
            critic_dims=range(D),
            eps=1e-3,
        )
        say(f"committed {idx}")


def learner(run_dir):
    say = _say("learner")
    ckpt = os.path.join(run_dir, "learner_step")
    step = int(open(ckpt).read()) if os.path.exists(ckpt) else 0  # the last checkpoint: may lag publications
    pub = PolicyPublisher(FileTransport(os.path.join(run_dir, "policy"), keep=2))
    store = ContextStore.open(os.path.join(run_dir, "contexts"), writable=False)
    log, replay, rng = ExperienceLog(run_dir), ReplayBuffer(), np.random.default_rng(os.getpid())
    while True:
        for _, ep in log.new_episodes():
            replay.add(ep)
        if replay.size:
            store.get(replay.take(rng.integers(0, replay.size, 4))["ctx_id"])  # verified reads
        step += 1
        if step % 3 == 0:
            say(f"published {pub.publish(step, {'w': np.full(2, float(step), np.float32)}, block=True)}")
        if step % 5 == 0:
            atomic_write(ckpt, str(step))


ROLES = {"actor": actor, "learner": learner}


def serve(run_dir):
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # killed roles are reaped at once: their pids vanish
    for line in sys.stdin:
        cmd, role = line.split()
        assert cmd == "start" and role in ROLES, line
        pid = os.fork()
        if pid == 0:
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            try:
                ROLES[role](run_dir)
            except BaseException:
                import traceback

                _line(traceback.format_exc())
            os._exit(1)
        _line(f"started {role} {pid}")


if __name__ == "__main__":
    {"serve": serve, **ROLES}[sys.argv[1]](sys.argv[2])
