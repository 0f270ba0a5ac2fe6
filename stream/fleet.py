"""Many actors on Ray, all feeding one learner through the network link.

``Fleet`` starts ``LearnerServer`` for the learner's run directory (in the learner's process: it
is the store's one writer) and N Ray actors (``ray.init()`` starts a local cluster unless given
an address), each running ``stream.launch.actor_main`` against it with its own run directory,
its own seed and ``num_robots`` simulated robots. Episodes and policies travel over the gRPC
link (``stream.remote``), never through Ray: Ray only starts the workers and tells them to stop,
with plain strings and numbers as arguments (Ray's control plane pickles them between its own
processes). The learner's log holds every actor's episodes, so robot minutes and the learner's
rate limiter count all of them.
"""

from __future__ import annotations

import os
import secrets
import threading
from collections.abc import Callable

from stream.layout import RunLayout
from stream.net import NetConfig
from stream.receiver import LearnerServer

__all__ = ["ActorWorker", "Fleet", "SEED_STRIDE"]

SEED_STRIDE = 7919  # actor i acts with the run's seed + i * SEED_STRIDE: no two draw the same resets


class ActorWorker:
    """One actor as a Ray actor (``ray.remote(max_concurrency=2)``, so ``stop`` reaches a running ``run``)."""

    def __init__(self, actor_dir: str, learner: str, token: str, seed_offset: int, num_robots: int | None):
        self.actor_dir, self.learner, self.token = actor_dir, learner, token
        self.seed_offset, self.num_robots = seed_offset, num_robots
        self._stop = threading.Event()

    def run(self, wait_s: float | None) -> dict:
        """Acts until stopped, then uploads the rest; -> {episodes, robot_minutes, versions}."""
        from stream.launch import actor_main

        out = actor_main(
            self.actor_dir,
            learner=self.learner,
            token=self.token,
            stop=self._stop,
            log=lambda s: None,
            wait_s=wait_s,
            num_robots=self.num_robots,
            seed_offset=self.seed_offset,
        )
        return {
            "episodes": len(out),
            "policy_versions": sorted({tuple(v) for s in out for v in s["policy_versions"]}),
        }

    def stop(self) -> None:
        self._stop.set()


class Fleet:
    """N Ray actors feeding the learner of ``run_dir``; ``on_commit(summary)`` after each upload."""

    def __init__(
        self,
        run_dir: str,
        num_actors: int,
        *,
        ray_address: str | None = None,
        num_robots: int | None = None,
        listen: str | None = None,
        on_commit: Callable[[dict], None] | None = None,
        wait_s: float = 1800.0,
        log: Callable[[str], None] = print,
    ):
        if num_actors < 1:
            raise ValueError(f"num_actors must be >= 1, got {num_actors}")
        import ray

        self.ray, self.log, self.wait_s = ray, log, wait_s
        if not ray.is_initialized():
            ray.init(address=ray_address, include_dashboard=False, log_to_driver=False)
        if listen is None:  # loopback for a local cluster; the node's address for workers elsewhere
            host = "127.0.0.1" if ray_address is None else ray.util.get_node_ip_address()
            listen = f"{host}:0"
        token = secrets.token_hex(24)  # this fleet's own: only its workers get it

        def committed(actor, index, learner_index, cols):
            if on_commit is not None:
                on_commit({"episode": learner_index, "actor": actor, "actor_episode": index, "columns": cols})

        self.server = LearnerServer(run_dir, listen, token=token, cfg=NetConfig(), log=log, on_commit=committed)
        self.server.start()
        remote = ray.remote(num_cpus=0, max_concurrency=2)(ActorWorker)
        base = os.path.abspath(RunLayout(run_dir).actors)  # Ray workers may run in another directory
        self.workers = [
            remote.remote(os.path.join(base, str(i)), self.server.address, token, i * SEED_STRIDE, num_robots)
            for i in range(num_actors)
        ]
        # No first-policy limit: an offline stage (conrft's) publishes nothing for as long as it takes.
        self._runs = [w.run.remote(None) for w in self.workers]
        log(f"fleet: {num_actors} actors on Ray feeding {self.server.address}")

    def check(self) -> None:
        """Raises the error of any actor that has died (an actor ends only when stopped)."""
        done, _ = self.ray.wait(self._runs, num_returns=len(self._runs), timeout=0)
        for ref in done:
            self.ray.get(ref)  # raises the worker's error
            raise RuntimeError("fleet: an actor ended before it was stopped")

    def stop(self) -> list[dict]:
        """Stops every actor, waits for their uploads, stops the server; -> each actor's summary."""
        try:
            for w in self.workers:
                w.stop.remote()
            return self.ray.get(self._runs, timeout=self.wait_s)
        finally:
            for w in self.workers:
                self.ray.kill(w)
            self.server.stop()
