"""Stage cache keys: built from the whole config, the upstream keys and the stage's own inputs."""

import dataclasses
from pathlib import Path

import pytest

from cvd.cache import STAGES, Stage, stage_key
from cvd.errors import CvdError
from cvd.pipeline import ProcessConfig


def changed(value):
    """Another value of the same kind (for a key; not necessarily a valid setting)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value + 1
    if value is None:
        return 1
    if isinstance(value, str):
        return value + "x"
    if isinstance(value, Path):
        return value / "other"
    if isinstance(value, (tuple, list)):
        return type(value)([*value, 1])
    raise TypeError(f"no other value for {value!r}: add its kind here")


@pytest.mark.parametrize("name", [s for s in STAGES if hasattr(ProcessConfig(), s)])
def test_every_field_of_a_stage_config_is_in_its_key(name):
    cfg = getattr(ProcessConfig(), name)
    key = stage_key(name, cfg, "upstream")
    assert stage_key(name, dataclasses.replace(cfg), "upstream") == key
    for field in dataclasses.fields(cfg):
        other = dataclasses.replace(cfg, **{field.name: changed(getattr(cfg, field.name))})
        assert stage_key(name, other, "upstream") != key, f"{name}.{field.name}"
    assert stage_key(name, cfg, "other upstream") != key
    assert stage_key(name, cfg, ("upstream", "prior")) != key
    assert stage_key(name, cfg, "upstream", {"input": "a"}) not in (key, stage_key(name, cfg, "upstream", {"input": "b"}))


def test_an_input_named_like_a_field_stands_for_it():
    cfg = ProcessConfig().prior
    by_contents = stage_key("prior", cfg, "upstream", {"weights": "sha"})
    assert stage_key("prior", dataclasses.replace(cfg, weights=Path("elsewhere")), "upstream", {"weights": "sha"}) == by_contents
    assert stage_key("prior", cfg, "upstream", {"weights": "other sha"}) != by_contents


def test_a_stage_checks_its_config_and_reuses_its_folder_only_for_its_key(tmp_path):
    with pytest.raises(CvdError, match="min_overlap"):
        Stage(tmp_path, "pairs", dataclasses.replace(ProcessConfig().pairs, min_overlap=2.0), "upstream")
    cfg = ProcessConfig().pairs
    runs = []

    def compute(root):
        runs.append(root)
        (root / "out.txt").write_text(str(len(runs)))
        return {"runs": len(runs)}

    def load(root):
        return (root / "out.txt").read_text()

    assert Stage(tmp_path, "pairs", cfg, "upstream").run(compute, load)[0] == "1"
    assert Stage(tmp_path, "pairs", cfg, "upstream").run(compute, load)[0] == "1" and len(runs) == 1
    value, key = Stage(tmp_path, "pairs", dataclasses.replace(cfg, max_gap=4), "upstream").run(compute, load)
    assert value == "2" and key == stage_key("pairs", dataclasses.replace(cfg, max_gap=4), "upstream")
    assert Stage(tmp_path, "pairs", cfg, "upstream").run(compute, load)[0] == "3"  # the folder holds one run
