"""stream.training_log: the per-episode rows kept up to date episode by episode equal the rows
rebuilt from the whole log, rolling means included, and start after the preloaded demonstrations."""

import json

import numpy as np

from acob.metrics import rolling_mean
from stream.buffers import ExperienceLog
from stream.layout import RunLayout
from stream.training_log import Stage2Rows, stage2_episodes


def _episode(rng, robot):
    n = int(rng.integers(3, 9))
    return {
        "n_exec": np.full(n, 3.0),
        "intervened": (rng.random(n) < 0.3).astype(np.float32),
        "success": np.full(n, float(rng.random() < 0.5), np.float32),
        "takeover": rng.integers(0, 3, n).astype(np.float32),
        "robot": np.full(n, robot, np.int32),
        "policy_step": np.sort(rng.integers(0, 50, n)),
    }


def test_incremental_rows_equal_a_rebuild_and_skip_the_preloaded_demonstrations(tmp_path):
    rng = np.random.default_rng(0)
    stream_dir = str(tmp_path / "stream")
    log = ExperienceLog(stream_dir)
    rows = Stage2Rows(stream_dir, window=5)
    for _ in range(3):  # demonstrations: not robot time once the preload marker says so
        log.write(_episode(rng, -1))
    assert len(rows.update()) == 3  # no marker yet: every committed episode counts
    with open(RunLayout(stream_dir).preloaded, "w") as f:
        json.dump({"episodes": 3}, f)
    seen = []
    for k in range(23):
        for _ in range(1 + k % 3):  # several robots can commit between two updates
            log.write(_episode(rng, k % 4))
        seen = rows.update()
        assert seen == stage2_episodes(stream_dir, window=5)
    assert [r["episode"] for r in seen] == list(range(len(seen))) and len(seen) == sum(1 + k % 3 for k in range(23))
    auto = [r["autonomous_success"] for r in seen]
    np.testing.assert_allclose([r["autonomous_success_rolling"] for r in seen], rolling_mean(auto, 5))
    minutes = np.cumsum([r["low_level_steps"] for r in seen]) / 15.0 / 60.0
    np.testing.assert_allclose([r["robot_minutes"] for r in seen], minutes)
