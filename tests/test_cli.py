import json
import subprocess
import sys

import pytest


def run_cvd(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "cvd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def assert_clean_error(proc, code=2, words=""):
    assert proc.returncode == code, proc.stderr
    assert proc.stderr.startswith("cvd: error:"), proc.stderr
    assert "Traceback" not in proc.stderr
    assert "hint:" in proc.stderr
    assert words in proc.stderr


def test_synth_then_eval_round_trip(tmp_path):
    out = tmp_path / "clip"
    p = run_cvd("synth", out, "--scene", "street", "--frames", "6", "--size", "96x64", "--seed", "3", "--quiet")
    assert p.returncode == 0, p.stderr
    assert (out / "video.mp4").stat().st_size > 0
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "complete"
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["width"] == 96 and cams["height"] == 64 and cams["units"] == "metric"
    assert [f["source_index"] for f in cams["frames"]] == list(range(6))
    p = run_cvd("eval", out, out, "--json", tmp_path / "m.json")
    assert p.returncode == 0, p.stderr
    assert "abs_rel" in p.stdout and "consistency" in p.stdout
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert metrics["depth"]["sequence"]["abs_rel"] == pytest.approx(0, abs=1e-7)
    # Output into a pipe that is already closed (cvd eval ... | head): the JSON is written, no traceback.
    (tmp_path / "m.json").unlink()
    proc = subprocess.Popen([sys.executable, "-m", "cvd.cli", "eval", str(out), str(out), "--json", str(tmp_path / "m.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()
    assert proc.wait(timeout=300) == 1
    assert proc.stderr.read() == ""
    assert json.loads((tmp_path / "m.json").read_text())["frames"] == 6


def test_bad_inputs_give_exit_2_without_traceback(tmp_path):
    assert_clean_error(run_cvd("eval", tmp_path / "missing", tmp_path / "missing2"), words="not found")
    (tmp_path / "empty").mkdir()
    assert_clean_error(run_cvd("eval", tmp_path / "empty", tmp_path / "empty"), words="not a result folder")
    bad = tmp_path / "bad"
    (bad / "depth").mkdir(parents=True)
    (bad / "cameras.json").write_text("{not json")
    assert_clean_error(run_cvd("eval", bad, bad), words="cannot read")
    assert_clean_error(run_cvd("synth", tmp_path / "x", "--size", "64"), words="WIDTHxHEIGHT")
    assert_clean_error(run_cvd("synth", tmp_path / "x", "--frames", "1"), words="--frames")
    assert_clean_error(run_cvd("synth", tmp_path / "x", "--scene", "moon"), words="invalid choice")
    assert_clean_error(run_cvd("synth", bad), words="exists")
    assert_clean_error(run_cvd("process", tmp_path / "clip.mp4"), words="--out")
    assert_clean_error(run_cvd("process", tmp_path / "clip.mp4", "--out", tmp_path / "o", "--preset", "fast?"),
                       words="preset not found")
    assert_clean_error(run_cvd("process", tmp_path / "clip.mp4", "--out", tmp_path / "o", "--stop-after", "flow"),
                       words="input not found")
    assert_clean_error(run_cvd("process", bad, "--out", tmp_path / "o", "--stop-after", "flow", "--intrinsics", "1,2"),
                       words="fx,fy,cx,cy")


def test_summary_counts_pairs_and_warns_when_little_can_be_triangulated_or_the_cpu_was_shared():
    from pathlib import Path

    from cvd.cli import summary_text

    losses = {"total": 1.0, "spatial": 1.0, "disparity": 1.0}
    report = {"status": "complete", "stopped_after": None, "total_seconds": 1.0, "seconds": {"frames": 1.0},
              "peak_rss_mb": {"frames": 1.0},
              "stages": {"frames": {"frames": 9, "depth_size": [64, 36]},
                         "sfm": {"registered": 9, "points": 100},
                         "finetune": {"pairs": 3, "epoch_pairs": 2, "pairs_dropped": 1, "initial": losses, "final": losses,
                                      "history": [{"phase": "warm_start", "triangulated_fraction": 0.14}]}}}
    assert "only 14 % of the pixels" in summary_text(report, Path("out"))
    assert "3 used (2 of them in the epochs), 1 dropped" in summary_text(report, Path("out"))
    report["stages"]["finetune"]["history"][0]["triangulated_fraction"] = 0.9
    assert "warning" not in summary_text(report, Path("out"))
    assert "warm-start loss climbed" not in summary_text(report, Path("out"))
    report["stages"]["finetune"]["history"][0].update(restarts=1, lr_scale=1 / 3)
    assert "best state 1 time(s) and finished at 0.33x" in summary_text(report, Path("out"))
    assert "hypervisor" not in summary_text(report, Path("out"))
    report["cpu_steal_share"] = 0.3
    assert "hypervisor gave 30 % of this machine's CPU time" in summary_text(report, Path("out"))


ROOM_SUMMARY = """\
cvd process: complete in 140.3 s
  frames      12 at 320x180, registered 12, sparse points 972
  focal       272 px (sfm)
  pairs       26 used (15 of them in the epochs), 0 dropped (too little valid flow)
  loss        0.5593 (prior) -> 0.0848 (spatial 0.385 -> 0.042 px, disparity 1.746 -> 0.426)
  seconds     frames 0.1, sfm 3.4, pairs 0.0, flow 0.7, prior 0.7, finetune 134.9, export 0.5; peak memory 860 MB
  machine     cpu: AMD EPYC (AVX2, 2 threads), fine-tuned in float32
  results     out/: frames/, depth/, depth_vis/, depth.mp4, pointcloud.ply, cameras.json, report.json"""


def test_the_summary_of_a_real_report():
    """report.json of a 12-frame rendered room through the default preset, and the summary cvd printed for it."""
    from pathlib import Path

    from cvd.cli import summary_text
    from cvd.report import RunSummary

    report = json.loads((Path(__file__).parent / "data" / "room_report.json").read_text())
    assert summary_text(report, Path("out")) == ROOM_SUMMARY
    summary = RunSummary.from_report(report)
    assert summary.depth_size == (320, 180) and summary.sfm.focal.determined and summary.finetune.warm_start.restarts == 0
    assert summary.finetune.final.total == report["stages"]["finetune"]["final"]["total"]


def test_every_process_option_shows_its_settings_docstring_and_default():
    """The help texts are the fields' docstrings and defaults, so they cannot drift from the settings."""
    from cvd.cli import PROCESS_OPTIONS, build_parser
    from cvd.pipeline import ProcessConfig
    from cvd.settings import plain_text, setting

    process = next(a for a in build_parser()._subparsers._group_actions[0].choices.values() if a.prog.endswith("process"))
    helps = {a.dest: a.help for a in process._actions}
    for option, (section, name) in PROCESS_OPTIONS.items():
        field = setting(ProcessConfig(), section, name)
        assert helps[option].startswith(plain_text(field.doc)), option
        assert helps[option].endswith(f"{section}.{name})" if section else f"{name})"), option
        if field.default is not None:
            value = field.default
            shown = {str(value), format(value, "g")} if isinstance(value, float) else {str(value)}
            assert any(f"(default: {v};" in helps[option] for v in shown), (option, value, helps[option])
    assert "with the next overlap frames" in helps["matching"] and "(default: 65; sfm.initial_fov)" in helps["fov"]
