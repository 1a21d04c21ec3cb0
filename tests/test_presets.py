"""Presets in pipelines/, ``--set`` overrides, ``cvd presets`` and the settings hash."""

import dataclasses
import tomllib

import pytest

from cvd.cli import build_parser, main, process_config
from cvd.errors import CvdError
from cvd.pipeline import (PRESET_DIR, ProcessConfig, apply_settings, load_preset, parse_override, preset_names,
                          preset_summaries, settings_hash)


def test_every_preset_sets_only_known_keys_and_says_what_it_is():
    assert set(preset_names()) == {"fast", "default", "quality", "paper"}
    for name, line in preset_summaries().items():
        assert len(line) > 20, name
        settings = tomllib.loads((PRESET_DIR / f"{name}.toml").read_text())
        config = load_preset(name)  # unknown keys or wrong types would raise
        for section, values in settings.items():
            if isinstance(values, dict):
                for key, value in values.items():
                    assert getattr(getattr(config, section), key) == value, f"{name}: {section}.{key}"
    paper, default, fast = load_preset("paper"), load_preset("default"), load_preset("fast")
    assert (paper.finetune.lr, paper.finetune.pairs_per_batch, paper.finetune.epochs) == (4e-4, 4, 20)
    assert paper.finetune.warm_start_steps == 0 and paper.finetune.robust_px == 0
    assert fast.finetune.warm_start_steps < default.finetune.warm_start_steps < load_preset("quality").finetune.warm_start_steps


def test_set_overrides_parse_toml_values():
    assert parse_override("finetune.epochs=5") == {"finetune": {"epochs": 5}}
    assert parse_override("finetune.lr=3e-4") == {"finetune": {"lr": 3e-4}}
    assert parse_override("sfm.camera_model=SIMPLE_RADIAL") == {"sfm": {"camera_model": "SIMPLE_RADIAL"}}
    assert parse_override("flow.use_masks=false") == {"flow": {"use_masks": False}}
    assert parse_override("threads=2") == {"threads": 2}
    config = apply_settings(ProcessConfig(), parse_override("sfm.intrinsics=[500, 500, 320, 180]"), "--set")
    assert config.sfm.intrinsics == (500, 500, 320, 180)
    for bad, words in [("finetune.epochs", "section.key=value"), ("a.b.c=1", "section.key=value"),
                       ("finetune.epoch=3", "unknown setting finetune.epoch"), ("finetune=3", "is a section"),
                       ("threads.x=1", "a single value"), ("finetune.epochs=many", "must be int"),
                       ("nothing=1", "unknown setting 'nothing'")]:
        with pytest.raises(CvdError, match=words):
            apply_settings(ProcessConfig(), parse_override(bad), "--set")


def test_cli_options_win_over_set_which_wins_over_the_preset():
    args = build_parser().parse_args(["process", "clip.mp4", "--out", "o", "--preset", "fast",
                                      "--set", "finetune.epochs=7", "--set", "finetune.lr=2e-4", "--lr", "5e-5"])
    config = process_config(args)
    assert config.finetune.epochs == 7 and config.finetune.lr == 5e-5
    assert config.finetune.warm_start_steps == load_preset("fast").finetune.warm_start_steps


def test_settings_hash_ignores_where_it_runs():
    base = load_preset("default")
    runtime = dataclasses.replace(base, threads=1, device="cpu")
    changed = apply_settings(load_preset("default"), {"finetune": {"epochs": 4}}, "test")
    assert settings_hash(base) == settings_hash(runtime) != settings_hash(changed)


def test_presets_command_lists_them(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name, line in preset_summaries().items():
        assert f"{name}  " in out and line in out


@pytest.mark.parametrize("setting, words", [
    ("frames.depth_long_side=0", "frames.depth_long_side must be >= 64"),
    ("sfm.overlap=0", "sfm.overlap must be >= 1"),
    ("sfm.min_registered=1.5", "sfm.min_registered must be in"),
    ("pairs.max_gap=0", "pairs.max_gap must be none or >= 1"),
    ("flow.dis_preset='slow'", "unknown DIS preset"),
    ("flow.fallback='raft'", "unknown flow fallback"),
    ("flow.fallback_min_area=0", "flow.fallback_min_area must be in"),
    ("flow.photometric_max=-1", "flow.photometric_max must be >= 0"),
    ("prior.name='resnet'", "unknown prior"),
    ("prior.weights='missing.safetensors'", "weights file not found"),
    ("finetune.fuse_rounds=0", "fuse_rounds"),
    ("finetune.edge_pick_margin=1", "edge_pick_margin in"),
    ("export.vis_percentiles=[98, 2]", "export.vis_percentiles must be two percentiles"),
    ("export.outlier_std=0", "export.outlier_std must be > 0"),
    ("device='tpu'", "unknown device"),
    ("threads=-1", "threads must be >= 0"),
])
def test_a_bad_setting_of_any_stage_stops_the_run_before_the_first_stage(setting, words, tmp_path):
    """Settings are checked up front: a bad export setting must not cost the user a whole run."""
    from cvd.pipeline import process

    (tmp_path / "clip").mkdir()
    config = apply_settings(ProcessConfig(), parse_override(setting), "--set")
    with pytest.raises(CvdError, match=words):
        process(tmp_path / "clip", tmp_path / "out", config, progress=False)
    assert not (tmp_path / "out").exists()


def test_the_threads_setting_caps_the_pools_of_torch_and_opencv(tmp_path):
    """A run with ``threads = 1`` (e.g. one of several batch jobs) leaves torch and OpenCV one thread
    each from its first stage on (in a child process: the caps are process-wide)."""
    import subprocess
    import sys

    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    (tmp_path / "in").mkdir()
    for k in range(8):
        cv2.imwrite(str(tmp_path / "in" / f"{k:02d}.png"), rng.integers(0, 255, (96, 128, 3), dtype=np.uint8))
    code = ("import cv2, torch\nfrom cvd.pipeline import ProcessConfig, process\n"
            f"process({str(tmp_path / 'in')!r}, {str(tmp_path / 'out')!r}, ProcessConfig(threads=1), stop_after='frames', "
            "progress=False)\nprint(cv2.getNumThreads(), torch.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert [int(v) for v in out] == [1, 1]  # one per core (2 here) without the cap
