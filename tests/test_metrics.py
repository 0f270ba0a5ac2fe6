"""Wilson intervals, the paper's episode metrics, rolling means, normalisation stats."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acob.metrics import episode_metrics, rolling_mean, training_curves, wilson_interval
from acob.normalize import compute_stats, load_stats, save_stats


def test_wilson_known_values():
    lo, hi = wilson_interval(19, 20)
    assert abs(lo - 0.7639) < 1e-3 and abs(hi - 0.9911) < 1e-3  # textbook value for 19/20
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and abs(hi - 0.1611) < 1e-3
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 500), st.data())
def test_wilson_contains_the_estimate_and_shrinks(n, data):
    k = data.draw(st.integers(0, n))
    lo, hi = wilson_interval(k, n)
    assert 0 <= lo <= k / n <= hi <= 1
    lo4, hi4 = wilson_interval(4 * k, 4 * n)
    assert hi4 - lo4 <= hi - lo + 1e-12


def test_episode_metrics_follow_the_paper():
    m = episode_metrics(True, 0, 90)
    assert m["autonomous_success"] == 1 and m["effective_success"] == 1
    m = episode_metrics(True, 9, 90)  # assisted completion
    assert m["autonomous_success"] == 0 and m["completion"] == 1 and abs(m["effective_success"] - 0.9) < 1e-12
    assert episode_metrics(False, 0, 30)["effective_success"] == 0


def test_rolling_mean_and_curves():
    x = np.arange(30, dtype=float)
    r = rolling_mean(x, 20)
    assert r[0] == 0 and r[19] == np.mean(x[:20]) and r[29] == np.mean(x[10:30])
    eps = [episode_metrics(i % 2 == 0, i % 3, 10) for i in range(25)]
    c = training_curves(eps)
    assert c["cumulative_interventions"][-1] == sum(i % 3 for i in range(25))
    assert len(c["autonomous_success_rolling"]) == 25


def test_norm_stats_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 7)) * np.arange(1, 8) + 3
    s = compute_stats(x)
    y = s.normalize(x)
    assert np.quantile(y, 0.01, axis=0) == pytest.approx(-np.ones(7), abs=1e-4)
    assert np.quantile(y, 0.99, axis=0) == pytest.approx(np.ones(7), abs=1e-4)
    np.testing.assert_allclose(s.unnormalize(y), x, rtol=1e-5, atol=1e-5)
    save_stats(str(tmp_path / "norm_stats.json"), {"actions": s})
    back = load_stats(str(tmp_path / "norm_stats.json"))["actions"]
    np.testing.assert_allclose(back.q99, s.q99)
    with pytest.raises(ValueError, match="NaN"):
        compute_stats(np.array([[np.nan]]))


def test_mcnemar_exact_one_sided():
    from acob.metrics import mcnemar_p, paired_counts

    before = [0] * 10 + [1] * 5
    after = [1] * 8 + [0] * 2 + [1] * 4 + [0]
    assert paired_counts(before, after) == (8, 1)
    # P(X >= 8 | X ~ Bin(9, 1/2)) = (C(9,8) + C(9,9)) / 512
    assert abs(mcnemar_p(before, after) - 10 / 512) < 1e-12
    assert mcnemar_p(after, before) > 0.99  # one-sided: losing is no evidence of gain
    assert mcnemar_p(before, before) == 1.0
    with pytest.raises(ValueError, match="paired"):
        mcnemar_p([1, 0], [1])


@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=60))
def test_mcnemar_is_a_valid_p_value(pairs):
    from acob.metrics import mcnemar_p

    before, after = zip(*pairs)
    p = mcnemar_p(before, after)
    assert 0.0 < p <= 1.0
    # More trials won only by the new policy never raises the p-value.
    assert mcnemar_p(before + (False,), after + (True,)) <= p + 1e-12
