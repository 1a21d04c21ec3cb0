"""``cvd bench`` on a one-clip suite: rows for the prior and a preset, another prior, ratios,
table, plots, resume."""

import json
import re

import pytest

from cvd import bench
from cvd.bench import BenchClip, BenchPrior, BenchSuite, run_bench
from cvd.errors import CvdError
from cvd.models import build_prior
from cvd.models.weights import save_weights


def test_bench_runs_scores_and_resumes(tmp_path, monkeypatch):
    suite = BenchSuite(10, (256, 144), [BenchClip("room", "room", 31)], presets=("fast",),
                       settings=["finetune.warm_start_steps=30", "frames.depth_long_side=256"])
    monkeypatch.setitem(bench.SUITES, "tiny", suite)
    monkeypatch.setattr(bench, "PRIOR_PRESET", "fast")  # the other prior runs under the suite's one preset
    weights = tmp_path / "lapdepth.safetensors"  # an untrained prior: fine-tuning still has to work from it
    save_weights(build_prior("lapdepth-lite"), weights, {"architecture": "LapDepthLite"})
    other = BenchPrior.parse(f"lapdepth-lite={weights}")
    results = run_bench("tiny", tmp_path / "out", threads=2, progress=False, priors=[other])
    tmp_path = tmp_path / "out"
    rows = {r["method"]: r for r in results["rows"]}
    assert set(rows) == {"constant", "prior", "fast", "prior[lapdepth-lite]", "fast[lapdepth-lite]"}
    assert all(r["exit"] == 0 for r in rows.values())
    lap, lap_prior = rows["fast[lapdepth-lite]"], rows["prior[lapdepth-lite]"]
    assert lap["abs_rel_vs_prior"] == pytest.approx(lap["abs_rel"] / lap_prior["abs_rel"], rel=1e-2)
    assert lap["abs_rel"] < lap_prior["abs_rel"]
    priors = {p["name"]: p for p in results["priors"]}
    assert set(priors) == {"pydnet", "lapdepth-lite"}
    assert 1.8e6 < priors["pydnet"]["parameters"] < 2.2e6 and priors["lapdepth-lite"]["parameters"] > 3e6
    for p in priors.values():
        assert p["fps_384x224"] > 0 and 5 < p["inference_increase_mb"] < 1000 and p["clips"] == 1
    assert priors["lapdepth-lite"]["finetuned_abs_rel"] == pytest.approx(lap["abs_rel"], abs=1e-4)
    assert priors["pydnet"]["prior_abs_rel"] == pytest.approx(rows["prior"]["abs_rel"], abs=1e-4)
    fast, prior = rows["fast"], rows["prior"]
    assert fast["abs_rel"] < prior["abs_rel"] and fast["abs_rel_vs_prior"] < 1
    assert fast["abs_rel"] < rows["constant"]["abs_rel"]
    true_f = fast["true_focal_px"]
    assert abs(fast["focal_px"] / true_f - 1) < 0.05 and fast["focal_source"] == "sfm"
    assert len(fast["abs_rel_by_frame"]) == 10 and fast["rotation_error_deg"] < 1.0
    assert fast["end_to_end_s"] > 0 and fast["peak_rss_mb"] > 100 and set(fast["seconds"]) >= {"sfm", "finetune"}
    table = (tmp_path / "results.md").read_text()
    assert "| room | fast |" in table and "| room | prior |" in table and "| lapdepth-lite | " in table
    from cvd.device import cpu_instruction_set

    isa = cpu_instruction_set()
    assert f"({isa})" in table.splitlines()[0]  # the header names the machine's instruction set ...
    assert re.search(rf"\| room \| fast \|.* \| {re.escape(isa)} \| (float32|bfloat16) \|", table)  # ... each time too
    for name in ("error_per_frame.png", "time_per_stage.png", "accuracy_vs_time.png"):
        assert (tmp_path / name).stat().st_size > 1000
    # a rerun reuses every row instead of processing again
    stamp = (tmp_path / "room" / "fast" / "report.json").stat().st_mtime_ns
    again = run_bench("tiny", tmp_path, threads=2, progress=False, priors=[other])
    assert (tmp_path / "room" / "fast" / "report.json").stat().st_mtime_ns == stamp
    assert json.dumps(again["rows"]) == json.dumps(results["rows"])
    with pytest.raises(CvdError, match="with the weights"):  # other weights under the same name are not mixed in
        run_bench("tiny", tmp_path, threads=2, progress=False, priors=[BenchPrior("lapdepth-lite", weights.parent / "new")])


def test_bench_prior_argument_is_checked(tmp_path):
    assert BenchPrior.parse("pydnet") == BenchPrior("pydnet", None)
    with pytest.raises(CvdError, match="unknown prior"):
        BenchPrior.parse("midas")
    with pytest.raises(CvdError, match="no weights file"):
        BenchPrior.parse(f"fastmde={tmp_path / 'missing.safetensors'}")
    with pytest.raises(CvdError, match="no shipped weights"):
        BenchPrior.parse("fastmde")


def test_bench_real_suite_cuts_an_rgbd_folder_into_clips_and_scores_each(tmp_path, capsys):
    """``cvd bench --suite real``: clips cut from an RGB-D folder (here a rendered clip written in
    the 7-Scenes layout), the constant-depth floor, the prior and the preset, every clip listed."""
    from cvd.cli import main
    from cvd.synth import SynthConfig, render_clip
    from tests.test_rgbd import _frames_layout

    clip = render_clip(SynthConfig(scene="room", frames=24, width=256, height=144, seed=32), tmp_path / "clip", progress=False)
    data = _frames_layout(clip, tmp_path / "rgbd")
    out = tmp_path / "bench"
    args = ["bench", "--suite", "real", "--data", str(data), "--clip-frames", "10", "--steps", "1", "2",
            "--clips-per-step", "1", "--presets", "fast", "--out", str(out), "--threads", "2", "--quiet",
            "--set", "finetune.warm_start_steps=30"]
    assert main(args) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert {(r["clip"], r["method"]) for r in rows} == {(c, m) for c in ("s1_00000", "s2_00000")
                                                       for m in ("constant", "prior", "fast")}
    gt = json.loads((out / "s2_00000" / "gt" / "report.json").read_text())
    assert gt["source_frames"][:3] == ["frame-000000.color.png", "frame-000002.color.png", "frame-000004.color.png"]
    for r in rows:
        assert r["exit"] == 0 and r["true_focal_px"] == pytest.approx(clip.read_cameras().frames[0].K[0, 0], abs=0.1)
    fast = [r for r in rows if r["method"] == "fast"]
    assert all(r["abs_rel"] < c["abs_rel"] for r, c in zip(fast, [r for r in rows if r["method"] == "constant"]))
    assert "| s2_00000 | fast |" in (out / "results.md").read_text()
    assert main(["bench", "--suite", "real", "--out", str(out)]) == 2
    assert "--suite real needs --data DIR" in capsys.readouterr().err


def test_the_prior_row_holds_the_keyframes_its_stage_gave_depth(tmp_path):
    """Frames between keyframes get depth from the fine-tuned network only; the prior's result folder
    must not list them, or scoring it fails on their missing depth."""
    import numpy as np

    from cvd.result import Cameras, FrameCamera, ResultFolder

    run = ResultFolder(tmp_path / "run")
    (run.root / "work" / "prior").mkdir(parents=True)
    frames = [FrameCamera(f"{k:06d}", k, k / 30, np.eye(3), np.eye(4), keyframe=k != 1) for k in range(3)]
    run.write_cameras(Cameras(8, 6, "sfm", frames))
    np.save(run.root / "work" / "prior" / "depth.npy", np.stack([np.full((6, 8), 1.0 + k, np.float32) for k in (0, 2)]))
    prior = ResultFolder(bench.prior_folder(run.root, tmp_path / "prior"))
    assert prior.read_cameras().names == ["000000", "000002"]
    assert float(prior.read_depth("000002").mean()) == 3.0
