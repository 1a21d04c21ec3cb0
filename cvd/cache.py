"""Stage caching: a stage's folder in the work folder is reused when its key matches.

A key is a fingerprint of the stage's config and of the keys of the stages it
reads, so changing any upstream parameter reruns everything downstream.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

from .result import read_json, write_json_atomic

STAGES = ("frames", "sfm", "pairs", "flow", "prior", "finetune", "inbetween", "export")  # in pipeline order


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
