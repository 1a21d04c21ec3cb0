"""Stage caching: a stage's folder in the work folder is reused when its key matches.

A key is a fingerprint of the stage's whole config, of the keys of the stages it
reads and of its own inputs (the input files, the weights), so changing any
setting reruns that stage and everything downstream. :class:`Stage` is the one
place keys are built.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TypeVar

from .result import read_json, write_json_atomic

STAGES = ("frames", "sfm", "pairs", "flow", "prior", "finetune", "inbetween", "export")  # in pipeline order
T = TypeVar("T")


def fingerprint(*parts) -> str:
    """Short stable hash of JSON-able parts (dataclasses are expanded)."""
    def plain(x):
        if dataclasses.is_dataclass(x):
            return dataclasses.asdict(x)
        return x
    text = json.dumps([plain(p) for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class StageDir:
    """The folder ``work/<name>`` of one stage, with its completion record ``stage.json``."""

    def __init__(self, work: Path, name: str):
        self.name = name
        self.path = Path(work) / name
        self.record = self.path / "stage.json"

    def is_done(self, key: str) -> bool:
        if not self.record.is_file():
            return False
        try:
            return read_json(self.record, "stage record").get("key") == key
        except Exception:
            return False

    def begin(self) -> Path:
        """Start afresh: remove any earlier (possibly half-written) output."""
        if self.path.exists():
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True)
        return self.path

    def finish(self, key: str, summary: dict) -> None:
        write_json_atomic(self.record, {"key": key, "summary": summary})

    def summary(self) -> dict:
        return read_json(self.record, "stage record")["summary"]


def stage_key(name: str, cfg, upstream: str | Sequence[str] = (), inputs: Mapping[str, object] | None = None) -> str:
    """The cache key of stage ``name``: every field of ``cfg`` (a dataclass), the keys of the stages
    it reads and its other ``inputs``. An input named like a field of ``cfg`` stands for that field
    (``weights=<checksum>`` keys a weights file by its contents instead of its path)."""
    settings = {**dataclasses.asdict(cfg), **(inputs or {})}
    return fingerprint(name, settings, [upstream] if isinstance(upstream, str) else list(upstream))


class Stage:
    """One cached stage: its config checked, its key (:func:`stage_key`) and its folder ``work/<name>``.

    Most stages compute into the folder and read their result back from it, fresh or reused::

        def run(rec, work, cfg: PairsConfig, upstream_key: str) -> tuple[list[tuple[int, int]], str]:
            stage = Stage(work, "pairs", cfg, upstream_key)
            return stage.run(lambda root: select_pairs(rec, cfg, root), load_pairs)  # (pairs, stage.key)

    where ``select_pairs`` writes into ``root`` and returns the summary for ``stage.json``. A stage that
    resumes from what an interrupted run left uses the steps one by one::

        stage = Stage(work, "finetune", cfg, (upstream_key, prior_key))
        if stage.done:
            return FinetuneResult.load(stage.path), stage.key
        if not resumable(stage.path, stage.key):
            stage.begin()
        ...
        stage.finish(summary)
    """

    def __init__(self, work: Path, name: str, cfg, upstream: str | Sequence[str] = (),
                 inputs: Mapping[str, object] | None = None):
        cfg.validate()
        self.dir = StageDir(work, name)
        self.key = stage_key(name, cfg, upstream, inputs)

    @property
    def path(self) -> Path:
        return self.dir.path

    @property
    def done(self) -> bool:
        """Whether the folder holds a finished run with this key."""
        return self.dir.is_done(self.key)

    def begin(self) -> Path:
        """Empty the folder for a fresh run; returns it."""
        return self.dir.begin()

    def finish(self, summary: dict) -> None:
        """Record the run as finished with this key and ``summary``."""
        self.dir.finish(self.key, summary)

    def run(self, compute: Callable[[Path], dict], load: Callable[[Path], T]) -> tuple[T, str]:
        """``load(folder)`` and the key; unless the folder is done, first ``compute(folder)`` into an
        emptied folder, which returns the summary, and record it. A fresh and a reused run so give the same."""
        if not self.done:
            self.finish(compute(self.begin()))
        return load(self.path), self.key
