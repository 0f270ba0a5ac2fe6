"""Chunk-wise action frame (stream.task_io.TaskIO(action_frame="chunk"), the horizon study)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from acob.config import get_preset
from acob.normalize import NormStats
from stream.demos import DemoWriter
from stream.task_io import TaskIO, chunk_frame_stats, model_overrides

NAME = "rubber_stopper_insertion"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    env = envs.make(NAME)
    cfg = get_preset("tiny", **model_overrides(env, get_preset("tiny")))
    rng = np.random.default_rng(0)
    d, s, p = env.action_size, env.state_size, env.privileged_size
    out = str(tmp_path_factory.mktemp("demos"))
    w = DemoWriter(out, task=NAME, instruction=env.instruction, action_size=d)
    for n in (30, 45):
        acts = rng.uniform(-0.01, 0.01, (n, d)).astype(np.float32)
        acts[:, 6] = rng.uniform(0, 1, n)  # the gripper: an absolute command
        w.add_episode(
            state=rng.normal(size=(n + 1, s)).astype(np.float32),
            privileged=rng.normal(size=(n + 1, p)).astype(np.float32),
            actions=acts,
            success=True,
        )
    w.finalize()
    stats = {
        "actions": NormStats(
            mean=np.zeros(d),
            std=np.ones(d),
            q01=-0.01 * np.ones(d),
            q99=0.01 * np.ones(d),
            min=np.r_[-0.01 * np.ones(6), 0.0],
            max=np.r_[0.01 * np.ones(6), 1.0],
        ),
        "state": NormStats(mean=np.zeros(s), std=np.ones(s), q01=-np.ones(s), q99=np.ones(s)),
        "privileged": NormStats(mean=np.zeros(p), std=np.ones(p), q01=-np.ones(p), q99=np.ones(p)),
    }
    chunk = TaskIO(env, cfg, stats, action_frame="chunk", chunk_stats=chunk_frame_stats(out, cfg))
    return env, cfg, stats, chunk, out


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_a_chunk_maps_to_its_cumulative_deltas_and_back(setup, seed):
    env, cfg, stats, chunk, _ = setup
    rng = np.random.default_rng(seed)
    a = rng.uniform(-0.01, 0.01, (cfg.horizon, env.action_size)).astype(np.float32)
    a[:, 6] = rng.uniform(0, 1, cfg.horizon)
    m = np.asarray(chunk.to_model(a))
    step = TaskIO(env, cfg, stats)
    # Arm dims: the model sees the running sum; the gripper is the step frame's absolute command.
    lo, span = np.asarray(chunk.c_lo), np.asarray(chunk.c_span)
    np.testing.assert_allclose((m + 1) / 2 * span + lo, np.c_[np.cumsum(a[:, :6], 0), a[:, 6:]], atol=1e-6)
    back = np.asarray(chunk.to_env(m))
    inside = np.all(np.abs(m) <= 1.0)
    if inside:
        np.testing.assert_allclose(back, a, atol=1e-6)
    # Whatever the model outputs, the env gets steps inside the demonstrations' step range.
    wild = np.asarray(chunk.to_env(rng.uniform(-3, 3, m.shape)))
    assert np.all(wild >= np.asarray(step.a_lo) - 1e-6) and np.all(wild <= np.asarray(step.a_lo + step.a_span) + 1e-6)


def test_the_demonstrations_fit_the_chunk_frame_range(setup):
    from stream.demos import action_chunks, load_demos

    env, cfg, _, chunk, out = setup
    for e in load_demos(out):
        c, _ = action_chunks(e["actions"], cfg.horizon)
        m = np.asarray(chunk.to_model(c))
        assert np.all(np.abs(m) <= 1.0) and m[..., :6].std() > 0.1  # inside, and using the range
        np.testing.assert_allclose(np.asarray(chunk.to_env(m)), c, atol=1e-6)  # and back to the same steps
    with pytest.raises(ValueError, match="chunk_stats"):
        TaskIO(env, cfg, setup[2], action_frame="chunk")
