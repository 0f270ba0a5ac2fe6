"""The demonstration format: round trip, norm stats, validation, chunking."""

import json

import numpy as np
import pytest

from stream.demos import DemoWriter, action_chunks, demo_meta, load_demos


def test_round_trip_and_stats(tmp_path):
    w = DemoWriter(str(tmp_path), task="t", instruction="do it", action_size=7)
    rng = np.random.default_rng(0)
    for i in range(3):
        n = 10 + i
        w.add_episode(
            state=rng.normal(size=(n + 1, 19)),
            privileged=rng.normal(size=(n + 1, 5)),
            actions=rng.normal(size=(n, 7)),
            success=i != 1,
        )
    stats = w.finalize()
    eps = load_demos(str(tmp_path))
    assert [len(e["actions"]) for e in eps] == [10, 11, 12]
    meta, loaded = demo_meta(str(tmp_path))
    assert meta["episodes"] == 3 and meta["successes"] == 2
    np.testing.assert_allclose(loaded["actions"].q01, stats["actions"].q01)
    with pytest.raises(ValueError, match="N \\+ 1"):
        w.add_episode(state=np.zeros((3, 19)), privileged=np.zeros((4, 5)), actions=np.zeros((3, 7)), success=True)
    with pytest.raises(ValueError, match="NaN"):
        w.add_episode(
            state=np.zeros((4, 19)), privileged=np.zeros((4, 5)), actions=np.full((3, 7), np.nan), success=True
        )
    assert json.load(open(tmp_path / "meta.json"))["format"] == 1


def test_action_chunks_pad_with_the_last_action():
    a = np.arange(5)[:, None].astype(float)
    chunks, valid = action_chunks(a, 3)
    assert chunks[:, :, 0].tolist() == [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]]
    assert valid.sum(1).tolist() == [3, 3, 3, 2, 1]


def test_dart_noise_scales_with_each_steps_own_motion():
    from types import SimpleNamespace

    from stream.collect import dart_noise

    two_arms = SimpleNamespace(action_slices=lambda: [slice(0, 7), slice(7, 14)])
    rng = np.random.default_rng(0)
    chunk = np.zeros((4000, 14), np.float32)
    chunk[:, 0:3] = [0.01, 0.0, 0.0]  # arm 1 translates 1 cm a step
    chunk[:, 10:13] = [0.0, 0.002, 0.0]  # arm 2 rotates 2 mrad a step
    chunk[:, [6, 13]] = 0.7  # grippers
    assert dart_noise(chunk, two_arms, 0.0, rng) is chunk
    out = dart_noise(chunk, two_arms, 0.3, np.random.default_rng(1))
    np.testing.assert_array_equal(out[:, [6, 13]], chunk[:, [6, 13]])  # end effectors as given
    np.testing.assert_array_equal(out[:, 3:6], 0.0)  # no motion, no noise
    np.testing.assert_array_equal(out[:, 7:10], 0.0)
    mag = 0.01 / np.sqrt(3.0)
    np.testing.assert_allclose((out[:, 0:3] - chunk[:, 0:3]).std(0), 0.3 * mag, rtol=0.05)
    np.testing.assert_allclose((out[:, 10:13] - chunk[:, 10:13]).std(0), 0.3 * 0.002 / np.sqrt(3.0), rtol=0.05)
    assert abs((out[:, 0:3] - chunk[:, 0:3]).mean()) < 0.05 * 0.3 * mag  # zero-mean
    again = dart_noise(chunk, two_arms, 0.3, np.random.default_rng(1))
    np.testing.assert_array_equal(out, again)  # reproducible from its rng
