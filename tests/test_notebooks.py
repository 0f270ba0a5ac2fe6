"""The analysis notebooks execute on a small saved run and produce their figures (so they cannot rot)."""

import os

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")


@pytest.mark.parametrize("name", ["training_dynamics", "evaluation", "stream_benchmark"])
def test_notebook_executes_and_plots(name, monkeypatch):
    monkeypatch.setenv("VLA_RUNS", os.path.join(DATA, "runs"))
    monkeypatch.setenv("VLA_BENCH", os.path.join(DATA, "bench_stream.jsonl"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(os.path.join(ROOT, "notebooks", f"{name}.ipynb"), as_version=4)
    nbclient.NotebookClient(
        nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": os.path.join(ROOT, "notebooks")}}
    ).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "the notebook drew no figure"


def test_analysis_reads_the_saved_runs():
    from experiments import analysis

    runs = analysis.load_runs(os.path.join(DATA, "runs"))
    assert {r["results"]["method"] for r in runs} == {"acob", "bc_only"} and all(r["eval"] for r in runs)
    for r in runs:
        if r["results"]["method"] == "bc_only":  # Stage I only: no online episodes
            assert not r["episodes"] and r["results"]["train_robot_minutes"] == 0
            continue
        minutes = [e["robot_minutes"] for e in r["episodes"]]
        assert minutes == sorted(minutes) and minutes[-1] == pytest.approx(r["results"]["train_robot_minutes"])
    bench = analysis.load_bench(os.path.join(DATA, "bench_stream.jsonl"))
    t, rate = analysis.throughput_curve(bench[0])
    assert len(t) and float(rate[-1]) == pytest.approx(bench[0]["cta_per_s"], rel=0.5)
