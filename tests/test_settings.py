"""One source of settings: the config dataclasses' fields, their docstrings, the presets that hold
only what differs from them, and docs/presets.md checked against them."""

import dataclasses
import io
import re
import tomllib
from pathlib import Path

import pytest

from cvd.finetune import FinetuneConfig
from cvd.pipeline import PRESET_DIR, ProcessConfig, load_preset, preset_names
from cvd.progress import progress_bar
from cvd.settings import field_docs, plain_text, setting, settings_of

PRESETS_DOC = Path(__file__).resolve().parents[1] / "docs" / "presets.md"


def all_settings(config: ProcessConfig) -> dict[str, object]:
    """``section.key`` (or ``key`` at the top level) -> value, for every field of ``config``."""
    out = {}
    for s in settings_of(config):
        if dataclasses.is_dataclass(s.default):
            out.update({f"{s.name}.{inner.name}": inner.default for inner in settings_of(s.default)})
        else:
            out[s.name] = s.default
    return out


def test_every_field_of_every_config_has_its_own_docstring():
    config = ProcessConfig()
    for section in settings_of(config):
        assert section.doc, section.name
        if dataclasses.is_dataclass(section.default):
            for s in settings_of(section.default):
                assert len(s.doc) > 10 and s.doc.endswith("."), f"{section.name}.{s.name}: {s.doc!r}"
    epochs = setting(config, "finetune", "epochs")
    assert (epochs.type, epochs.default, epochs.doc) == ("int", 3, "Passes over the kept pairs (0: warm start only).")
    assert setting(config, "frames", "min_frames").default == 8  # the value in ProcessConfig, not FramesConfig's own
    assert set(field_docs(FinetuneConfig)) == {f.name for f in dataclasses.fields(FinetuneConfig)}
    assert plain_text("see :func:`fuse_views` and ``fuse_rounds``") == "see fuse_views and fuse_rounds"


def test_the_dataclass_defaults_are_the_default_preset():
    assert ProcessConfig() == load_preset("default")
    assert tomllib.loads((PRESET_DIR / "default.toml").read_text()) == {}


@pytest.mark.parametrize("name", ["fast", "paper", "quality"])
def test_a_preset_sets_only_what_differs_from_the_defaults(name):
    settings = tomllib.loads((PRESET_DIR / f"{name}.toml").read_text())
    defaults = all_settings(ProcessConfig())
    flat = {f"{section}.{key}": value for section, values in settings.items() for key, value in values.items()}
    assert flat and all(key in defaults for key in flat), name
    assert [key for key, value in flat.items() if value == defaults[key]] == [], f"{name} repeats a default"


def _doc_value(text: str):
    """A value as docs/presets.md writes it: none, true, 0.34, `"auto"`, `pydnet`, [2, 98], 1e-4."""
    text = text.strip().strip("`")
    if text == "none":
        return None
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _comparable(value):
    return list(value) if isinstance(value, tuple) else value


def presets_doc_rows() -> list[tuple[list[str], dict[str, str]]]:
    """The rows of docs/presets.md's settings tables: their ``section.key`` names and their cells by column."""
    rows, section, header = [], None, None
    for line in PRESETS_DOC.read_text().splitlines():
        if line.startswith("## "):
            sections = re.findall(r"`\[(\w+)\]`", line)
            section, header = (sections[0] if len(sections) == 1 else None), None
        elif line.startswith("| key |"):
            header = [cell.strip() for cell in line.strip("|").split("|")]
        elif header and line.startswith("| `"):
            cells = dict(zip(header, (cell.strip() for cell in line.strip("|").split("|"))))
            keys = re.findall(r"`([\w.]+)`", cells["key"])
            rows.append(([k if "." in k or section is None else f"{section}.{k}" for k in keys], cells))
    return rows


def test_docs_presets_lists_every_setting_with_its_default():
    defaults = all_settings(ProcessConfig())
    listed = []
    for keys, cells in presets_doc_rows():
        listed += keys
        default = re.sub(r"\s*\(.*\)$", "", cells["default"])  # "1024 (`fast`: 768)": the default comes first
        values = [default] if len(keys) == 1 else default.split(", ")
        values = values * len(keys) if len(values) == 1 else values  # "`start`, `end` | none": one for both
        assert len(values) == len(keys), keys
        for key, text in zip(keys, values):
            assert key in defaults, f"docs/presets.md lists {key}, which is no setting"
            assert _doc_value(text) == _comparable(defaults[key]), f"docs/presets.md: {key} = {text}"
    assert sorted(listed) == sorted(defaults), set(defaults) ^ set(listed)


def test_docs_presets_shows_the_presets_values():
    configs = {name: all_settings(load_preset(name)) for name in preset_names()}
    checked = 0
    for keys, cells in presets_doc_rows():
        for name, text in re.findall(r"\(`(\w+)`: ([^)]+)\)", cells["default"]) if len(keys) == 1 else []:
            assert _doc_value(text) == _comparable(configs[name][keys[0]]), f"{name}: {keys[0]} = {text}"
            checked += 1
        columns = [c for c in cells if " / " in c]  # the finetune table's column "`fast` / `quality` / `paper`"
        for column in columns:
            names = re.findall(r"`(\w+)`", column)
            for name, text in zip(names, cells[column].split(" / ")) if cells[column] else []:
                if text.strip() != "-":  # "-": the setting does nothing in that preset
                    assert _doc_value(text) == _comparable(configs[name][keys[0]]), f"{name}: {keys[0]} = {text}"
                    checked += 1
    assert checked > 40


def test_a_progress_bar_off_a_terminal_writes_few_plain_lines():
    log = io.StringIO()  # not a TTY, as a batch log
    for _ in progress_bar(range(100_000), file=log, desc="flow", unit="pair"):
        pass
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 2  # the start and the end, nothing in between
    assert lines[-1].startswith("flow: 100%") and "100000/100000" in lines[-1]
    quiet = io.StringIO()
    for _ in progress_bar(range(10), enabled=False, file=quiet):
        pass
    assert quiet.getvalue() == ""
