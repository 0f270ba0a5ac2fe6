"""The demo's table: ACoB beside its control arm, with the paired comparison and operator completion."""

from experiments.analysis import demo_table as table

BASE = {
    "task": "rubber_stopper_insertion",
    "preset": "cpu",
    "interventions": 120,
    "intervention_rate": 0.1,
    "train_robot_minutes": 2.0,
    "training_episodes": 9,
    "trials": 30,
    "stage1_autonomous_success_rate": 0.4,
    "stage1_wilson_low": 0.25,
    "stage1_wilson_high": 0.57,
}


def test_table_shows_both_arms_and_the_paired_test():
    acob = {
        **BASE,
        "autonomous_success_rate": 0.7,
        "wilson_low": 0.52,
        "wilson_high": 0.83,
        "gained_trials": 10,
        "lost_trials": 1,
        "mcnemar_p": 0.0059,
        "operator_completion": 0.92,
    }
    control = {
        **BASE,
        "autonomous_success_rate": 0.4,
        "wilson_low": 0.25,
        "wilson_high": 0.57,
        "gained_trials": 2,
        "lost_trials": 2,
        "mcnemar_p": 0.6875,
        "operator_completion": 0.85,
        "interventions": 300,
    }
    text = table(acob, control, wall_s=600.0)
    lines = {ln.split("  ")[0]: ln for ln in text.splitlines()}
    assert "0.70 [0.52, 0.83]" in lines["final success (Wilson 95%)"]
    assert "0.40 [0.25, 0.57]" in lines["final success (Wilson 95%)"]
    assert "10 / 1" in lines["paired trials: gained / lost"] and "2 / 2" in lines["paired trials: gained / lost"]
    assert "0.0059" in lines["McNemar p (final > Stage I)"] and "0.6875" in lines["McNemar p (final > Stage I)"]
    assert "0.92" in lines["operator completion (Stage II)"] and "0.85" in lines["operator completion (Stage II)"]
    assert "control (stage1_only)" in text and "10.0 min" in text


def test_table_without_control_or_an_evaluation_says_na():
    res = {
        **BASE,
        "autonomous_success_rate": None,
        "operator_completion": None,
        "mcnemar_p": None,
        "gained_trials": None,
        "lost_trials": None,
    }
    text = table(res)
    assert "control" not in text
    assert "n/a" in [ln for ln in text.splitlines() if ln.startswith("final success")][0]
    assert "n/a" in [ln for ln in text.splitlines() if ln.startswith("McNemar")][0]
