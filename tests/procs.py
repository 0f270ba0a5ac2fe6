"""A stream.launch role as a child process, its output drained and searchable (process tests)."""

import os
import re
import signal
import subprocess
import threading
import time

from stream.actor_loop import ActorConfig
from stream.launch import init_run, spawn
from stream.learner_loop import StreamConfig


def tiny_reach_run(run_dir: str) -> None:
    """The run the process tests kill and restart: tiny preset, reach env, a quick learner."""
    init_run(
        run_dir,
        preset="tiny",
        env_factory="reach",
        stream=StreamConfig(batch=8, warmup_steps=2, n_pub=2, checkpoint_every=4, poll_s=0.1),
        actor=ActorConfig(max_decisions=12),
    )


class Proc:
    """A child process whose output a thread drains, so a full pipe can never stall it."""

    def __init__(self, run_dir, role, *extra, env=None):
        env = dict(os.environ, PYTHONPATH=os.getcwd(), PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu", **(env or {}))
        self.p = spawn(run_dir, role, *extra, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self):
        for line in self.p.stdout:
            self.lines.append(line)

    def tail(self, n=30):
        return "".join(self.lines[-n:])

    def read_until(self, pattern, timeout, start=0):
        """Waits for a line matching ``pattern`` at or after line ``start``; fails if the process dies first."""
        rx, deadline, i = re.compile(pattern), time.time() + timeout, start
        while time.time() < deadline:
            while i < len(self.lines):
                if m := rx.search(self.lines[i]):
                    return m
                i += 1
            if self.p.poll() is not None:
                self._t.join(5)
                if any(rx.search(x) for x in self.lines[i:]):
                    return next(rx.search(x) for x in self.lines[i:] if rx.search(x))
                raise AssertionError(f"process exited ({self.p.returncode}) before {pattern!r}:\n" + self.tail())
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {pattern!r}:\n" + self.tail())

    def kill(self):
        self.p.send_signal(signal.SIGKILL)
        self.p.wait()
        self._t.join(5)

    def wait(self, timeout):
        self.p.wait(timeout=timeout)
        self._t.join(5)
        return self.p.returncode
