"""``cvd bench`` on a one-clip suite: rows for the prior and a preset, ratios, table, plots, resume."""

import json

from cvd import bench
from cvd.bench import BenchClip, BenchSuite, run_bench


def test_bench_runs_scores_and_resumes(tmp_path, monkeypatch):
    suite = BenchSuite(10, (256, 144), [BenchClip("room", "room", 31)], presets=("fast",),
                       settings=["finetune.warm_start_steps=30", "frames.depth_long_side=256"])
    monkeypatch.setitem(bench.SUITES, "tiny", suite)
    results = run_bench("tiny", tmp_path, threads=2, progress=False)
    rows = {r["method"]: r for r in results["rows"]}
    assert set(rows) == {"prior", "fast"} and rows["fast"]["exit"] == 0
    fast, prior = rows["fast"], rows["prior"]
    assert fast["abs_rel"] < prior["abs_rel"] and fast["abs_rel_vs_prior"] < 1
    assert len(fast["abs_rel_by_frame"]) == 10 and fast["rotation_error_deg"] < 1.0
    assert fast["end_to_end_s"] > 0 and fast["peak_rss_mb"] > 100 and set(fast["seconds"]) >= {"sfm", "finetune"}
    table = (tmp_path / "results.md").read_text()
    assert "| room | fast |" in table and "| room | prior |" in table
    for name in ("error_per_frame.png", "time_per_stage.png", "accuracy_vs_time.png"):
        assert (tmp_path / name).stat().st_size > 1000
    # a rerun reuses every row instead of processing again
    stamp = (tmp_path / "room" / "fast" / "report.json").stat().st_mtime_ns
    again = run_bench("tiny", tmp_path, threads=2, progress=False)
    assert (tmp_path / "room" / "fast" / "report.json").stat().st_mtime_ns == stamp
    assert json.dumps(again["rows"]) == json.dumps(results["rows"])
