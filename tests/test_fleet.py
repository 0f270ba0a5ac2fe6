"""Many actors on a local Ray cluster feeding one learner over the network link (stream.fleet)."""

import numpy as np
import pytest

from stream.actor_loop import ActorConfig
from stream.buffers import ExperienceLog
from stream.context_store import ContextStore
from stream.launch import init_run, main
from stream.layout import RunLayout
from stream.learner_loop import StreamConfig
from stream.training_log import committed_robot_minutes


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
        # Lockstep: each actor's episodes wait for the learner's paced updates, so that actors act
        # with its later policies however fast or loaded this machine is.
        stream=StreamConfig(
            batch=8, warmup_steps=2, n_pub=2, checkpoint_every=1000, poll_s=0.1, updates_per_robot_s=4.0, lockstep=True
        ),
        actor=ActorConfig(max_decisions=12),
    )
    # The command of the README's "Scaling out" section, in this process (its Ray cluster is local).
    assert main([f"--run_dir={run_dir}", "--role=both", "--num_actors=3", "--robot_minutes=0.5"]) == 0
    assert committed_robot_minutes(run_dir) >= 0.5  # robot minutes sum over the actors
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
    # Each actor acted with published policies beyond the first, and its resets were its own.
    first_states = {}
    for i in range(3):
        local = ExperienceLog(f"{RunLayout(run_dir).actors}/{i}")
        steps = {int(s) for j in local.indices() for s in local.read(j, keys={"policy_step"})["policy_step"]}
        assert len(steps) > 1 and max(steps) > 0, (i, steps)
        first_states[i] = local.read(0, keys={"state"})["state"][0].tobytes()
    assert len(set(first_states.values())) == 3
