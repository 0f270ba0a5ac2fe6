"""conrft's demonstration buffer: demos enter R and C as the run's first episodes, every step a correction.

No physics: a stand-in task with the stopper's sizes, demonstrations written
in the demo format, and the tiny model's real prefix contexts.
"""

import os
import types

import numpy as np
import pytest

from acob.config import get_preset
from acob.state import init_il
from experiments.methods import method_spec
from stream.buffers import ExperienceLog, ReplayBuffer
from stream.demos import DemoWriter, demo_meta
from stream.launch import init_run, load_run
from stream.task_io import TaskIO, model_overrides, preload_demos, preloaded_episodes
from stream.training_log import stage2_episodes

ENV = types.SimpleNamespace(
    name="stand_in",
    instruction="insert the stopper",
    state_size=19,
    privileged_size=22,
    action_size=7,
    executed_steps=3,
    action_slices=lambda: [slice(0, 7)],
)


LENGTHS = (10, 7, 12)


def write_stand_in_demos(path):
    """Three stand-in demonstrations (LENGTHS steps) at ``path``, and the tiny model over them:
    (demos dir, cfg, il, graphs, io, model overrides)."""
    demos = str(path)
    rng = np.random.default_rng(0)
    w = DemoWriter(demos, task="stand_in", instruction=ENV.instruction, action_size=7)
    for n in LENGTHS:
        w.add_episode(
            state=rng.normal(size=(n + 1, 19)),
            privileged=rng.normal(size=(n + 1, 22)),
            actions=rng.uniform(-0.01, 0.01, (n, 7)),
            success=True,
        )
    w.finalize()
    overrides = model_overrides(ENV, get_preset("tiny"))
    cfg = get_preset("tiny", **overrides)
    graphs, il = init_il(cfg, method_spec("acob").acob, __import__("jax").random.key(0))
    return demos, cfg, il, graphs, TaskIO(ENV, cfg, demo_meta(demos)[1]), overrides


@pytest.fixture(scope="module")
def preloaded(tmp_path_factory):
    root = tmp_path_factory.mktemp("hil")
    stream_dir = str(root / "stream")
    lengths = LENGTHS
    demos, cfg, il, graphs, io, overrides = write_stand_in_demos(root / "demos")
    spec = method_spec("conrft")
    init_run(stream_dir, preset="tiny", env_factory="none", model_overrides=overrides, acob=spec.acob, il_state=il)
    codec = load_run(stream_dir).codec
    preload_demos(stream_dir, demos, cfg, spec.acob, il, graphs, io, codec, executed_steps=3, as_corrections=True)
    return stream_dir, lengths, (demos, cfg, spec, il, graphs, io, codec)


def test_demos_become_corrections_in_r_and_c(preloaded):
    stream_dir, lengths, _ = preloaded
    log = ExperienceLog(stream_dir)
    assert log.indices() == [0, 1, 2] and preloaded_episodes(stream_dir) == 3
    replay = ReplayBuffer()
    for (_, ep), n in zip(log.new_episodes(), lengths):
        decisions = -(-n // 3)
        assert len(ep["ctx_id"]) == decisions and ep["n_exec"].sum() == n
        assert np.all(ep["c"] == 1) and np.all(ep["intervened"] == 1)
        assert ep["done"][-1] == 1 and ep["rewards"].sum() == 1.0 and ep["rewards"][-1, int(ep["n_exec"][-1]) - 1] == 1
        replay.add(ep)
    assert len(replay.corrections) == replay.size  # the 50/50 sampler draws half of each batch from them
    assert stage2_episodes(stream_dir) == []  # demonstrations are not robot time


def test_preload_is_idempotent(preloaded):
    stream_dir, _, (demos, cfg, spec, il, graphs, io, codec) = preloaded
    preload_demos(stream_dir, demos, cfg, spec.acob, il, graphs, io, codec, executed_steps=3, as_corrections=True)
    assert ExperienceLog(stream_dir).indices() == [0, 1, 2]
    os.remove(os.path.join(stream_dir, "preloaded.json"))  # as if killed before the marker: resumes, no duplicates
    preload_demos(stream_dir, demos, cfg, spec.acob, il, graphs, io, codec, executed_steps=3, as_corrections=True)
    assert ExperienceLog(stream_dir).indices() == [0, 1, 2] and preloaded_episodes(stream_dir) == 3


def test_acob_demos_are_bc_eligible_successes_not_corrections(preloaded, tmp_path):
    """ACoB (Eq. 13): demos enter R as successful episodes (always BC-eligible), never as
    corrections (the ranking loss must not rank them against a made-up proposal)."""
    _, lengths, (demos, cfg, _, il, graphs, io, codec) = preloaded
    spec = method_spec("acob")
    stream_dir = str(tmp_path / "acob")
    init_run(
        stream_dir,
        preset="tiny",
        env_factory="none",
        model_overrides=model_overrides(ENV, get_preset("tiny")),
        acob=spec.acob,
        il_state=il,
    )
    preload_demos(stream_dir, demos, cfg, spec.acob, il, graphs, io, codec, executed_steps=3)
    replay = ReplayBuffer()
    for _, ep in ExperienceLog(stream_dir).new_episodes():
        assert np.all(ep["c"] == 0) and np.all(ep["intervened"] == 0) and np.all(ep["success"] == 1)
        np.testing.assert_array_equal(ep["a_prop"], ep["a_exec"])
        replay.add(ep)
    assert replay.episodes == len(lengths) and len(replay.corrections) == 0


def test_a_dart_demonstration_stores_its_executed_commands_for_the_critic_and_its_labels_for_bc(tmp_path):
    """A DART demonstration executes noisy commands (``executed``) labelled with the expert's clean
    ones (``actions``): the critic's a_exec is what ran, BC's a_bc the labels, each chunk the H
    steps from its decision on, in the policy's range."""
    import jax

    rng = np.random.default_rng(1)
    demos = str(tmp_path / "demos")
    w = DemoWriter(demos, task="stand_in", instruction=ENV.instruction, action_size=7)
    n = 11
    labels = rng.uniform(-0.01, 0.01, (n, 7)).astype(np.float32)
    noisy = labels + rng.normal(0, 0.003, (n, 7)).astype(np.float32)
    w.add_episode(
        state=rng.normal(size=(n + 1, 19)),
        privileged=rng.normal(size=(n + 1, 22)),
        actions=labels,
        executed=noisy,
        success=True,
    )
    w.finalize()
    overrides = model_overrides(ENV, get_preset("tiny"))
    cfg = get_preset("tiny", **overrides)
    spec = method_spec("acob")
    graphs, il = init_il(cfg, spec.acob, jax.random.key(0))
    io = TaskIO(ENV, cfg, demo_meta(demos)[1])
    stream_dir = str(tmp_path / "stream")
    init_run(stream_dir, preset="tiny", env_factory="none", model_overrides=overrides, acob=spec.acob, il_state=il)
    preload_demos(stream_dir, demos, cfg, spec.acob, il, graphs, io, load_run(stream_dir).codec, executed_steps=3)
    ep = ExperienceLog(stream_dir).read(0)
    idx = np.minimum(np.arange(0, n, 3)[:, None] + np.arange(cfg.horizon), n - 1)
    np.testing.assert_allclose(ep["a_exec"], np.clip(np.asarray(io.to_model(noisy[idx])), -1, 1), atol=1e-6)
    np.testing.assert_allclose(ep["a_bc"], np.clip(np.asarray(io.to_model(labels[idx])), -1, 1), atol=1e-6)
    assert np.abs(ep["a_exec"] - ep["a_bc"]).max() > 1e-3  # they differ: the noise is in a_exec only
    np.testing.assert_array_equal(ep["a_prop"], ep["a_exec"])  # no correction
    assert np.all(ep["c"] == 0)
