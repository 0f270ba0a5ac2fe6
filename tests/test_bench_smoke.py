"""The benchmark entry points run end to end at the tiny preset (what a GPU call would run)."""

from stream.bench import bench_modes


def test_bench_modes_fills_a_store_and_reports_each_mode(tmp_path):
    rows = bench_modes(
        "tiny",
        ["acob_stream", "naive_context_access"],
        minutes=0.02,
        batch=4,
        episodes=2,
        steps=4,
        run_dir=str(tmp_path / "run"),
        log=lambda s: None,
    )
    assert [r["mode"] for r in rows] == ["acob_stream", "naive_context_access"]
    for r in rows:
        assert r["host_peak_rss_bytes"] > 0 and r["bytes_read"] >= 0
        assert r["bytes_read_per_cycle"] == r["bytes_read"] / max(r["cta_cycles"], 1)
