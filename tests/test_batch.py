"""``cvd batch``: clip discovery and safe output names, failures recorded, reruns skipped, Ray local mode."""

import json
import os

import pytest

from cvd.batch import BatchConfig, find_clips, run_batch
from cvd.cli import main
from cvd.errors import CvdError
from cvd.synth import SynthConfig, render_clip

# small enough for CI: ~10 frames at 256x144, a short warm start and one epoch at half of that
# (default's 0.34 would leave the network an input of 64x64)
QUICK = ["finetune.warm_start_steps=20", "finetune.epochs=1", "finetune.resolution=0.5", "frames.depth_long_side=256",
         "sfm.max_features=1024"]


def _touch(path, data=b"x"):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_clip_discovery_and_safe_names(tmp_path):
    src, outside = tmp_path / "in", tmp_path / "outside"
    _touch(src / "a" / "b.mp4")
    _touch(src / "a_b.mp4")
    _touch(src / "a" / "b.mov")  # same stem as a/b.mp4 in the same folder
    _touch(src / "trip" / "day 1 (best)!.MP4")
    _touch(src / "..hidden.mp4")
    _touch(src / "shots" / "0001.png")
    _touch(src / "shots" / "0002.png")
    _touch(src / "shots" / "notes.txt")
    _touch(outside / "secret.mp4")
    _touch(outside / "frames" / "0001.png")
    os.symlink(outside / "secret.mp4", src / "link.mp4")
    os.symlink(outside / "frames", src / "linked_dir")
    clips, skipped = find_clips(src)
    by_name = {c.name: c.output for c in clips}
    assert set(by_name) == {"a/b.mp4", "a_b.mp4", "a/b.mov", "trip/day 1 (best)!.MP4", "..hidden.mp4", "shots"}
    outputs = list(by_name.values())
    assert len(set(o.lower() for o in outputs)) == len(outputs)  # no collisions, even on case-insensitive disks
    for o in outputs:
        parts = o.split("/")
        assert all(p and not p.startswith(".") for p in parts) and ".." not in parts
        assert all(ch.isalnum() or ch in "._-" for p in parts for ch in p)
    assert by_name["a_b.mp4"] == "a_b" and by_name["shots"] == "shots"
    assert by_name["a/b.mp4"].startswith("a/b-") and by_name["a/b.mov"].startswith("a/b-")
    assert by_name["trip/day 1 (best)!.MP4"] == "trip/day_1__best__"
    assert len(skipped) == 2 and any("link.mp4" in s for s in skipped) and any("linked_dir" in s for s in skipped)


@pytest.fixture(scope="module")
def batch_input(tmp_path_factory):
    """Two good rendered clips, a corrupt video and a 3-frame clip."""
    root = tmp_path_factory.mktemp("batch")
    src = root / "in"
    (src / "day").mkdir(parents=True)
    for k, seed in enumerate((11, 12)):
        gt = render_clip(SynthConfig(scene="room", frames=10, width=256, height=144, seed=seed), root / f"gt{k}",
                         progress=False)
        os.rename(gt.frames_dir, src / "day" / f"clip{k}")
    _touch(src / "broken.mp4", b"this is not a video" * 100)
    short = render_clip(SynthConfig(scene="room", frames=3, width=256, height=144, seed=13), root / "gt_short",
                        progress=False)
    os.rename(short.frames_dir, src / "short")
    return root, src


def _statuses(summary):
    return {row["clip"]: row for row in summary["clips"]}


def test_batch_records_failures_and_skips_done_clips(batch_input):
    root, src = batch_input
    out = root / "out"
    first = run_batch(src, out, BatchConfig(overrides=QUICK, jobs=1), progress=False)
    rows = _statuses(first)
    assert {k: r["status"] for k, r in rows.items()} == {
        "day/clip0": "complete", "day/clip1": "complete", "broken.mp4": "failed", "short": "failed"}
    assert rows["broken.mp4"]["exit_code"] == 2 and "broken.mp4" in rows["broken.mp4"]["error"]
    assert rows["short"]["exit_code"] == 2 and "usable frame" in rows["short"]["error"]
    for name in ("day/clip0", "day/clip1"):
        r = rows[name]
        assert r["frames"] == 10 and r["consistency_px_final"] < r["consistency_px_prior"]
        assert (out / r["output"] / "report.json").is_file() and (out / r["log"]).is_file()
        log = (out / r["log"]).read_text()
        assert "\r" not in log and "finetune: done in" in log and "export: done in" in log  # a line per stage, no bars
    assert json.loads((out / "batch_summary.json").read_text())["counts"] == {"complete": 2, "failed": 2}
    assert (out / "batch_summary.csv").read_text().count("\n") == 5

    logs = {p: p.stat().st_mtime_ns for p in (out / "logs").rglob("*.log")}
    second = run_batch(src, out, BatchConfig(overrides=QUICK, jobs=1), progress=False)
    rows = _statuses(second)
    assert [rows[n]["status"] for n in ("day/clip0", "day/clip1")] == ["skipped", "skipped"]
    assert "--retry-failed" in rows["short"]["error"]
    assert {p: p.stat().st_mtime_ns for p in (out / "logs").rglob("*.log")} == logs  # no clip ran again

    changed = run_batch(src, out, BatchConfig(overrides=QUICK, retry_failed=True, jobs=1), progress=False)
    assert _statuses(changed)["short"]["status"] == "failed"
    assert {p: p.stat().st_mtime_ns for p in (out / "logs").rglob("*.log")} != logs


def test_batch_with_ray_gives_the_same_summary(batch_input):
    root, src = batch_input
    ray_summary = run_batch(src, root / "out_ray", BatchConfig(overrides=QUICK, ray_address="local", threads=1),
                            progress=False)
    rows = _statuses(ray_summary)
    assert {k: r["status"] for k, r in rows.items()} == {
        "day/clip0": "complete", "day/clip1": "complete", "broken.mp4": "failed", "short": "failed"}
    assert rows["short"]["exit_code"] == 2


def test_batch_cli_errors(tmp_path, capsys):
    assert main(["batch", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "input folder not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no clips found" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--set", "finetune.nope=1"]) == 2
    assert "finetune.nope" in capsys.readouterr().err


def test_ray_missing_is_a_clear_error(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    src = tmp_path / "in"
    _touch(src / "clip.mp4")
    with pytest.raises(CvdError, match="--ray needs Ray") as err:
        run_batch(src, tmp_path / "o", BatchConfig(overrides=QUICK, ray_address="local"), progress=False)
    assert "pip install" in err.value.hint
