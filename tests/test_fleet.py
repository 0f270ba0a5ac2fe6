"""Many actors on a local Ray cluster feeding one learner over the network link (stream.fleet)."""

import numpy as np
import pytest

from stream.actor_loop import ActorConfig
from stream.buffers import ExperienceLog
from stream.context_store import ContextStore
from stream.launch import init_run, run_in_process
from stream.layout import RunLayout
from stream.learner_loop import StreamConfig


@pytest.fixture
def ray_cluster():
    import ray

    yield ray
    ray.shutdown()


def test_three_ray_actors_feed_one_learner_and_swap_to_its_policies(tmp_path, ray_cluster):
    run_dir = str(tmp_path / "run")
    init_run(
        run_dir,
        preset="tiny",
        env_factory="reach",
        stream=StreamConfig(batch=8, warmup_steps=2, n_pub=2, checkpoint_every=1000, poll_s=0.1),
        actor=ActorConfig(max_decisions=12),
    )
    seen = []
    summary = run_in_process(run_dir, robot_minutes=1.0, num_actors=3, on_episode=seen.append, log=lambda s: None)
    assert summary["cta_cycles"] > 0
    log = ExperienceLog(run_dir)
    store = ContextStore.open(RunLayout(run_dir).contexts, writable=False)
    keys = []
    try:
        for i in log.indices():
            ep = log.read(i)
            store.get(np.concatenate([ep["ctx_id"], ep["next_ctx_id"]]))  # every context is there
            keys.append((int(ep["source_actor"][0]), int(ep["source_episode"][0])))
    finally:
        store.close()
    actors = {a for a, _ in keys}
    assert len(actors) == 3 and len(set(keys)) == len(keys)  # all three, no episode twice
    assert log.indices() == list(range(len(keys)))  # one id sequence: no collisions
    assert sum(s["low_level_steps"] for s in seen) / 15 / 60 >= 1.0  # robot minutes sum over actors
    # Each actor acted with published policies beyond the first, and its resets were its own.
    first_states = {}
    for i in range(3):
        local = ExperienceLog(f"{RunLayout(run_dir).actors}/{i}")
        steps = {int(s) for j in local.indices() for s in local.read(j, keys={"policy_step"})["policy_step"]}
        assert len(steps) > 1 and max(steps) > 0, (i, steps)
        first_states[i] = local.read(0, keys={"state"})["state"][0].tobytes()
    assert len(set(first_states.values())) == 3
