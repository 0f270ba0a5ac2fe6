"""Table I from run directories (experiments.analysis.table_one): seeds pooled, gain, minutes to 95%."""

import csv
import json
import os

import numpy as np
import pytest

from acob.metrics import wilson_interval
from experiments import analysis


def _run(root, name, method, successes, stage1, rolling, minutes=45.0, preset="small", seed=0, reward=None):
    d = os.path.join(root, name)
    os.makedirs(d)
    res = {
        "task": "rubber_stopper_insertion",
        "method": method,
        "ablation": "none",
        "preset": preset,
        "obs": "privileged",
        "train_robot_minutes": minutes,
    }
    json.dump(res, open(os.path.join(d, "results.json"), "w"))
    cfg = {"task": res["task"], "method": method, "preset": preset, "robot_minutes": minutes, "seed": seed}
    if reward is not None:
        cfg["reward"] = reward
    json.dump(cfg, open(os.path.join(d, "config.json"), "w"))
    for fname, ok in (("eval.json", successes), ("eval_stage1.json", stage1)):
        json.dump(
            {"successes": sum(ok), "trials": len(ok), "success": ok, "decision_steps": [30] * len(ok)},
            open(os.path.join(d, fname), "w"),
        )
    with open(os.path.join(d, "episodes.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["robot_minutes", "autonomous_success_rolling"])
        w.writeheader()
        for i, r in enumerate(rolling):
            w.writerow({"robot_minutes": 0.5 * (i + 1), "autonomous_success_rolling": r})


def test_seeds_pool_into_one_row_with_gain_and_minutes_to_95(tmp_path):
    _run(tmp_path, "s0", "acob", [1] * 19 + [0], [1] * 10 + [0] * 10, [0.5, 0.9, 0.96, 0.99])
    _run(tmp_path, "s1", "acob", [1] * 18 + [0] * 2, [1] * 12 + [0] * 8, [0.4, 0.8, 0.9], seed=1)
    _run(tmp_path, "longer", "acob", [1] * 20, [1] * 10 + [0] * 10, [], minutes=90.0)  # another recipe
    _run(tmp_path, "bc", "bc_only", [1] * 14 + [0] * 6, [1] * 14 + [0] * 6, [], minutes=0.0)
    _run(tmp_path, "other", "acob", [0] * 20, [0] * 20, [], preset="cpu")  # another preset: its own row
    table = analysis.table_one(analysis.load_runs(str(tmp_path)))
    longer = [r for r in table if r["robot_minutes"] == [90.0]]
    assert len(longer) == 1 and longer[0]["seeds"] == 1  # a different recipe is not pooled as a seed
    rows = {(r["method"], r["preset"]): r for r in table if r not in longer}
    a = rows[("acob", "small")]
    assert (a["seeds"], a["successes"], a["trials"]) == (2, 37, 40)
    assert a["wilson"] == pytest.approx(wilson_interval(37, 40))
    assert a["gain"] == pytest.approx(37 / 40 - 22 / 40)
    assert a["minutes_to_level"] == [1.5, None]  # the first episode at rolling >= 0.95; never
    assert a["mean_success_time_s"] == pytest.approx(30 * 3 / 15)
    assert rows[("bc_only", "small")]["gain"] is None  # no Stage II: no gain to report
    assert rows[("acob", "cpu")]["seeds"] == 1
    md = analysis.markdown(table)
    assert "37/40 = 92 [80, 97]" in md and "1.5, never" in md and "+38" in md


def test_trial_times_follow_the_evaluated_executed_horizon():
    from experiments.analysis import trial_times

    ev = {"success": [1, 0, 1], "decision_steps": [30, 90, 45]}
    np.testing.assert_allclose(trial_times({"eval": ev}), [6.0, 9.0])  # H_e = 3 at 15 Hz
    # hil_serl decides every control step: the same decision counts are a third of the time.
    np.testing.assert_allclose(trial_times({"eval": {**ev, "executed_steps": 1}}), [2.0, 3.0])


def test_summary_names_the_command_that_reproduces_the_run(tmp_path):
    import dataclasses

    from experiments.pipeline import TrainConfig

    tc = TrainConfig(
        task="vial_transfer",
        preset="small",
        method="conrft",
        robot_minutes=45.0,
        seed=2,
        offline_cycles=500,
        lockstep=False,
    )
    cmd = analysis.train_command(dataclasses.asdict(tc))
    assert cmd.startswith("python -m experiments.train ")
    flags = dict(f[2:].split("=", 1) for f in cmd.split()[3:])
    assert flags == {
        "task": "vial_transfer",
        "preset": "small",
        "method": "conrft",
        "seed": "2",
        "offline_cycles": "500",
        "lockstep": "false",
    }  # robot_minutes=45 is the default
    _run(tmp_path, "r", "acob", [1] * 19 + [0], [1] * 10 + [0] * 10, [0.5, 0.96])
    for name in ("eval.json", "eval_stage1.json"):  # evaluations as evaluate_policy writes them
        p = os.path.join(tmp_path, "r", name)
        ev = json.load(open(p))
        ev.update(autonomous_success_rate=ev["successes"] / ev["trials"], wilson_low=0.1, wilson_high=0.9)
        json.dump(ev, open(p, "w"))
    json.dump(dataclasses.asdict(TrainConfig(preset="small")), open(os.path.join(tmp_path, "r", "config.json"), "w"))
    s = analysis.write_summary(os.path.join(tmp_path, "r"), machine="one NVIDIA H100")
    assert json.load(open(os.path.join(tmp_path, "r", "summary.json"))) == s
    assert s["final"]["successes"] == 19 and s["stage1"]["rate"] == 0.5 and s["minutes_to_95"] == 1.0
    assert s["command"] == "python -m experiments.train --preset=small" and s["machine"] == "one NVIDIA H100"


def test_table_one_pairs_each_seed_against_its_stage1_and_the_report_replaces_its_block(tmp_path):
    from acob.metrics import mcnemar_p

    runs = tmp_path / "runs"
    _run(runs, "s0", "acob", [1] * 19 + [0], [1] * 10 + [0] * 10, [0.5, 0.9])
    _run(runs, "s1", "acob", [1] * 18 + [0] * 2, [1] * 12 + [0] * 8, [0.4], seed=1)
    row = analysis.table_one(analysis.load_runs(str(runs)))[0]
    before, after = [1] * 10 + [0] * 10 + [1] * 12 + [0] * 8, [1] * 19 + [0] + [1] * 18 + [0] * 2
    assert row["paired_trials"] == 40 and row["gained_lost"] == (15, 0)
    assert row["mcnemar_p"] == pytest.approx(mcnemar_p(before, after)) and row["mcnemar_p"] < 1e-4
    md = tmp_path / "results.md"
    md.write_text("# Results\n\nprose kept\n")
    png = tmp_path / "fig" / "table_one.png"
    analysis.write_report(str(runs), str(md), str(png))
    first = md.read_text()
    assert first.startswith("# Results\n\nprose kept\n") and "15 / 0, 3.05e-05" in first and png.exists()
    md.write_text(first + "\nafter the table\n")
    analysis.write_report(str(runs), str(md), str(png))  # regenerated in place, the rest kept
    again = md.read_text()
    assert again.count(analysis.TABLE_START) == 1 and again.endswith("after the table\n")


def test_training_dynamics_draws_every_online_run_of_the_task_from_its_episodes(tmp_path):
    runs = tmp_path / "runs"
    _run(runs, "acob10", "acob", [1] * 4, [1] * 4, [0.1, 0.4, 0.8])
    _run(runs, "control10", "stage1_only", [1] * 4, [1] * 4, [0.2, 0.2])
    _run(runs, "bc", "bc_only", [1] * 4, [1] * 4, [], minutes=0.0)  # no Stage-II episodes
    other = runs / "other_task"
    _run(other, "vial", "acob", [1] * 4, [1] * 4, [0.5])
    res = json.load(open(other / "vial" / "results.json"))
    json.dump(dict(res, task="vial_transfer"), open(other / "vial" / "results.json", "w"))
    loaded = analysis.load_runs(str(runs))
    curves = {c["run"]: c for c in analysis.training_dynamics(loaded, "rubber_stopper_insertion")}
    assert sorted(curves) == ["acob10", "control10"]  # the offline run and the other task are left out
    assert curves["acob10"]["minutes"] == [0.5, 1.0, 1.5]
    assert curves["acob10"]["autonomous_success_rolling"] == [0.1, 0.4, 0.8]
    assert curves["control10"]["method"] == "stage1_only"
    named = analysis.training_dynamics(loaded, "rubber_stopper_insertion", names=["control10"])
    assert [c["run"] for c in named] == ["control10"]
    md, png, dyn = tmp_path / "r.md", tmp_path / "t.png", tmp_path / "figs" / "training_dynamics.png"
    analysis.write_report(str(runs), str(md), str(png), dynamics_png=str(dyn))
    assert dyn.exists() and dyn.stat().st_size > 1000


def test_a_run_given_another_reward_than_its_methods_gets_its_own_labelled_row(tmp_path):
    _run(tmp_path, "sparse", "acob", [1] * 10, [1] * 5 + [0] * 5, [])
    _run(tmp_path, "sparse_said", "acob", [1] * 10, [1] * 5 + [0] * 5, [], seed=1, reward="env")
    _run(tmp_path, "dense", "acob", [0] * 10, [1] * 5 + [0] * 5, [], reward="progress")
    _run(tmp_path, "dopamine", "robo_dopamine", [1] * 10, [1] * 5 + [0] * 5, [], reward="progress")
    runs = {os.path.basename(r["dir"]): analysis.label(r) for r in analysis.load_runs(str(tmp_path))}
    assert runs == {
        "sparse": "acob",
        "sparse_said": "acob",
        "dense": "acob (progress reward)",
        "dopamine": "robo_dopamine",
    }
    rows = {r["method"]: r for r in analysis.table_one(analysis.load_runs(str(tmp_path)))}
    assert rows["acob (progress reward)"]["successes"] == 0 and rows["acob"]["trials"] == 10
