"""``cvd process`` end to end on a small rendered clip: outputs, accuracy gain, caching, resume, bad input."""

import re
import shutil

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch

from cvd.bench import prior_folder
from cvd.errors import EXIT_RECONSTRUCTION, EXIT_USAGE, CvdError
from cvd.finetune import stage as finetune_stage
from cvd.metrics import evaluate
from cvd.pipeline import ProcessConfig, apply_settings, load_preset, preset_names, process
from cvd.result import Cameras, ResultFolder, read_json, write_json_atomic
from cvd.synth import SynthConfig, render_clip

# 120 warm-start steps: with 60 the fine-tuned depth of the 16-frame clip below came out worse than the third
# default prior on one machine (AbsRel 0.0810 against 0.0778, 2026-12-20); 120 gave 0.0534, 200 0.0495.
FAST = {"finetune": {"warm_start_steps": 120, "epochs": 2, "resolution": 0.5}, "threads": 2}


def _fast_config() -> ProcessConfig:
    return apply_settings(load_preset("default"), FAST, "test")


@pytest.fixture(scope="module")
def clip_run(tmp_path_factory):
    """16 rendered frames at 320x180 through the whole pipeline."""
    root = tmp_path_factory.mktemp("process")
    gt = render_clip(SynthConfig(scene="room", frames=16, width=320, height=180, seed=77), root / "gt", progress=False)
    result = process(gt.frames_dir, root / "out", _fast_config(), progress=False)
    return gt, result


def test_outputs_follow_the_format(clip_run):
    gt, result = clip_run
    out = ResultFolder(result.out)
    assert result.report["status"] == "complete" and out.is_complete()
    seconds, cpu = result.report["seconds"], result.report["cpu_seconds"]
    assert set(cpu) == set(seconds) and cpu["finetune"] > 0.5 * seconds["finetune"]  # training keeps a core busy
    assert 0 <= result.report["cpu_steal_share"] < 1
    cams = out.read_cameras()
    assert len(cams.frames) == 16
    for f in cams.frames:
        d = out.read_depth(f.name)
        assert d.shape == (cams.height, cams.width) and (d > 0).all() and np.isfinite(d).all()
        assert (out.root / "depth_vis" / f"{f.name}.png").is_file()
    video = cv2.VideoCapture(str(out.root / "depth.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 16
    assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 3 * cams.width
    cloud = o3d.io.read_point_cloud(str(out.root / "pointcloud.ply"))
    assert len(cloud.points) > 1000 and cloud.has_colors()


def test_finetuning_lowers_loss_and_improves_depth(clip_run, tmp_path):
    gt, result = clip_run
    ft = result.report["stages"]["finetune"]
    assert ft["final"]["total"] < 0.8 * ft["initial"]["total"]
    assert [h["phase"] for h in ft["history"]] == ["prior", "warm_start", "epoch", "epoch", "final"]
    assert 0 < ft["epoch_pairs"] < ft["pairs"]  # the epochs leave out the gap-1 pairs (finetune.epoch_min_gap)
    prior = evaluate(prior_folder(result.out, tmp_path / "prior"), gt.root)
    final = evaluate(result.out, gt.root)
    assert final["consistency"]["mean"] < 0.7 * prior["consistency"]["mean"]
    assert final["depth"]["sequence"]["abs_rel"] < prior["depth"]["sequence"]["abs_rel"]
    assert final["depth"]["sequence"]["abs_rel"] < 0.12


def test_rerun_reuses_every_stage(clip_run):
    gt, result = clip_run
    record = result.out / "work" / "finetune" / "stage.json"
    before = record.stat().st_mtime_ns
    again = process(gt.frames_dir, result.out, _fast_config(), resume=True, progress=False)
    assert record.stat().st_mtime_ns == before
    assert again.report["seconds"]["finetune"] < 1.0 and again.report["cpu_seconds"]["finetune"] < 1.0
    assert again.report["status"] == "complete"
    with pytest.raises(CvdError, match="already holds a complete result"):
        process(gt.frames_dir, result.out, _fast_config(), progress=False)


def test_interrupted_finetuning_resumes(clip_run, tmp_path, monkeypatch):
    gt, result = clip_run
    out = tmp_path / "out"
    shutil.copytree(result.out / "work", out / "work", ignore=shutil.ignore_patterns("finetune"))
    calls = {"n": 0}
    step = torch.optim.Adam.step

    def interrupting_step(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == FAST["finetune"]["warm_start_steps"] + 10:  # in the epochs, after the warm start's checkpoint
            raise KeyboardInterrupt
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", interrupting_step)
    with pytest.raises(KeyboardInterrupt):
        process(gt.frames_dir, out, _fast_config(), progress=False)
    assert not ResultFolder(out).is_complete()
    assert (out / "work" / "finetune" / "checkpoint.pt").is_file()
    monkeypatch.setattr(torch.optim.Adam, "step", step)
    again = process(gt.frames_dir, out, _fast_config(), resume=True, progress=False)
    ft = again.report["stages"]["finetune"]
    assert ft["resumed"] and again.report["status"] == "complete"
    assert [h["phase"] for h in ft["history"]] == ["prior", "warm_start", "epoch", "epoch", "final"]


def test_a_clip_with_more_keyframes_than_a_window_is_fine_tuned_in_windows_and_resumes_in_one(
        clip_run, tmp_path, monkeypatch):
    gt, result = clip_run
    out = tmp_path / "out"
    shutil.copytree(result.out / "work", out / "work", ignore=shutil.ignore_patterns("finetune"))
    config = apply_settings(_fast_config(), {"finetune": {"window_frames": 8, "window_overlap": 2}}, "test")
    tuned = []
    fine_tune_window = finetune_stage.fine_tune_window

    def interrupted_in_the_second(*args, **kwargs):
        tuned.append(args[2].cameras.names[0])
        if len(tuned) == 2:
            raise KeyboardInterrupt
        return fine_tune_window(*args, **kwargs)

    monkeypatch.setattr(finetune_stage, "fine_tune_window", interrupted_in_the_second)
    with pytest.raises(KeyboardInterrupt):
        process(gt.frames_dir, out, config, progress=False)
    first_window = (out / "work" / "finetune" / "windows" / "0.json").stat().st_mtime_ns
    monkeypatch.setattr(finetune_stage, "fine_tune_window", lambda *a, **k: tuned.append(a[2].cameras.names[0])
                        or fine_tune_window(*a, **k))
    again = process(gt.frames_dir, out, config, resume=True, progress=False)
    assert tuned == ["000000", "000004", "000004", "000008"]  # the rerun starts in the window it stopped in
    assert (out / "work" / "finetune" / "windows" / "0.json").stat().st_mtime_ns == first_window
    ft = again.report["stages"]["finetune"]
    assert [w["frames"] for w in ft["windows"]] == [[0, 8], [4, 12], [8, 16]]
    assert ft["pairs_across_windows"] > 0
    whole, windowed = evaluate(result.out, gt.root), evaluate(out, gt.root)
    assert windowed["depth"]["sequence"]["abs_rel"] <= 1.3 * whole["depth"]["sequence"]["abs_rel"] + 0.01
    assert windowed["consistency"]["mean"] <= 1.5 * whole["consistency"]["mean"] + 0.002
    seams = windowed["window_seams"]  # pairs whose frames two windows' networks predicted
    assert seams["across_pixels"] > 0 and seams["across"] <= 1.5 * seams["inside"]
    assert "window_seams" not in whole


def test_bad_inputs(clip_run, tmp_path):
    gt, _ = clip_run
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(gt.frames_dir.glob("*.png"))[:5]:
        shutil.copy(p, few / p.name)
    with pytest.raises(CvdError, match="only 5 usable frame") as err:
        process(few, tmp_path / "o", _fast_config(), progress=False)
    assert err.value.code == EXIT_USAGE
    assert not (tmp_path / "o" / "report.json").exists()
    with pytest.raises(CvdError, match="unknown setting finetune.epoch"):
        apply_settings(ProcessConfig(), {"finetune": {"epoch": 3}}, "test")
    with pytest.raises(CvdError, match="must be int"):
        apply_settings(ProcessConfig(), {"finetune": {"epochs": "many"}}, "test")
    assert {"default", "paper"} <= set(preset_names())
    assert load_preset("paper").finetune.epochs == 20


def test_a_wrong_reconstruction_stops_before_training(clip_run, tmp_path):
    """SfM poses off by 2 degrees each (as a failed map that still registers every frame): the
    flow no longer fits the camera geometry, and fine-tuning stops with exit 3, nothing written."""
    gt, result = clip_run
    assert result.report["stages"]["finetune"]["flow_residual_px"] < 0.5
    out = tmp_path / "out"
    shutil.copytree(result.out / "work", out / "work", ignore=shutil.ignore_patterns("finetune", "export"))
    path = out / "work" / "sfm" / "cameras.json"
    cams = Cameras.from_json(read_json(path, "SfM cameras"))
    rng = np.random.default_rng(0)
    for f in cams.frames:
        turn = np.eye(4)
        turn[:3, :3] = cv2.Rodrigues(rng.normal(size=3) / np.sqrt(3) * np.radians(2.0))[0]
        f.cam_from_world = turn @ f.cam_from_world
    write_json_atomic(path, cams.to_json())
    with pytest.raises(CvdError, match="do not explain the optical flow") as err:
        process(gt.frames_dir, out, _fast_config(), resume=True, progress=False)
    assert err.value.code == EXIT_RECONSTRUCTION
    assert "nan" not in str(err.value) and re.search(r"lowest at \d{6} \(\d+ %\)", str(err.value))
    assert not (out / "report.json").exists() and not (out / "depth").exists()


def test_cli_reuses_the_run_and_prints_a_summary(clip_run):
    import subprocess
    import sys

    import cvd

    gt, result = clip_run
    assert cvd.process is process  # the Python API is the pipeline's entry point
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "process", str(gt.frames_dir), "--out", str(result.out),
                        "--preset", "default", "--warm-start-steps", "60", "--epochs", "2", "--resolution", "0.5",
                        "--threads", "2", "--resume", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "cvd process: complete" in p.stdout and "loss" in p.stdout and "pointcloud.ply" in p.stdout
    assert "sfm: reused from the cache" in p.stderr and "prior: reused from the cache" in p.stderr  # the log
    from cvd.device import cpu_instruction_set

    # every time is shown with what ran it: the instruction set and the fine-tuning's precision
    isa = re.escape(cpu_instruction_set())
    assert re.search(rf"machine     cpu: .* \({isa}, 2 threads\), fine-tuned in (float32|bfloat16)", p.stdout), p.stdout
    assert result.report["machine"]["instruction_set"] == cpu_instruction_set()
    assert result.report["stages"]["finetune"]["training_dtype"] in ("float32", "bfloat16")


def test_prior_is_aligned_to_the_sfm_scale(clip_run):
    from cvd.prior import PriorDepth, sparse_depth_samples
    from cvd.sfm import Reconstruction

    gt, result = clip_run
    rec = Reconstruction.load(result.out / "work" / "sfm")
    prior = PriorDepth.load(result.out / "work" / "prior")
    ratios = []
    for k, d in enumerate(prior.depth):
        uv, z = sparse_depth_samples(rec, k)
        ratios.append(np.median(z / d[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]))
    assert abs(np.median(ratios) - 1) < 0.05  # one clip-wide scale: the median frame is aligned ...
    assert prior.summary["frames_with_scale"] == len(prior.depth)  # ... and every frame sees enough points


@pytest.mark.parametrize("name", ["fastmde", "lapdepth-lite"])
def test_the_other_priors_fine_tune(clip_run, tmp_path, name):
    from cvd.models import build_prior
    from cvd.models.weights import save_weights

    gt, result = clip_run
    torch.manual_seed(0)
    net = build_prior(name)
    save_weights(net, tmp_path / "w.safetensors", {"architecture": type(net).__name__})
    out = tmp_path / "out"
    shutil.copytree(result.out / "work", out / "work", ignore=shutil.ignore_patterns("prior", "finetune"))
    config = apply_settings(_fast_config(), {"prior": {"name": name, "weights": str(tmp_path / "w.safetensors")}}, "test")
    run = process(gt.frames_dir, out, config, resume=True, progress=False)
    ft = run.report["stages"]["finetune"]
    assert run.report["status"] == "complete" and run.report["seconds"]["sfm"] < 1.0  # upstream stages reused
    # untrained, the prior is nearly constant depth: a low geometric loss on this short-baseline clip, which
    # fine-tuning must not blow up (measured 0.558 -> 0.570 lapdepth-lite, -> 0.285 fastmde) ...
    assert ft["final"]["total"] < 1.2 * ft["initial"]["total"]
    prior = evaluate(prior_folder(run.out, tmp_path / "prior"), gt.root)["depth"]["sequence"]["abs_rel"]
    # ... while the depth itself gets much better (measured AbsRel 0.137 -> 0.097 lapdepth-lite, whose 96x54
    # working frames are resized to 96x48; when the priors padded: -> 0.065 lapdepth-lite, -> 0.031 fastmde)
    assert evaluate(out, gt.root)["depth"]["sequence"]["abs_rel"] < 0.75 * prior


def test_peak_memory_is_the_runs_own_not_its_parents():
    """ru_maxrss survives exec on Linux: a run started by a process holding 1 GB must not report it."""
    import subprocess
    import sys

    held = np.ones(1 << 27)  # 1 GB, touched
    code = "from cvd.pipeline import _peak_rss_mb; print(_peak_rss_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert held.sum() > 0 and child < 900
