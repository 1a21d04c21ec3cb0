"""Loading and saving network weights safely, with metadata and a checksum.

Weights from users are untrusted: ``.safetensors`` files are read without
unpickling, ``.pt`` files only with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from ..errors import CvdError

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "pydnet_default.safetensors"


def state_checksum(state: dict[str, torch.Tensor]) -> str:
    """sha256 over tensor names, shapes, dtypes and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_weights(model: torch.nn.Module, path: Path, metadata: dict, half: bool = True) -> None:
    """Write ``model``'s weights (float16 by default) with JSON metadata and checksum, atomically."""
    state = {k: (v.half() if half and v.is_floating_point() else v).contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {"metadata": json.dumps(metadata), "sha256": state_checksum(state)}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    save_file(state, str(tmp), metadata=meta)
    os.replace(tmp, path)


def require_weights_file(path: Path) -> Path:
    """``path`` as a Path; CvdError when no file is there."""
    path = Path(path)
    if not path.is_file():
        raise CvdError(f"weights file not found: {path}", hint="pass --weights with a checkpoint written by cvd train-prior")
    return path


def read_weights(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """Read a weights file; returns (float32 state dict, metadata). Raises CvdError when
    the file is missing, corrupt, fails its checksum or is not a plain tensor file."""
    path = require_weights_file(path)
    meta: dict = {}
    if path.suffix == ".safetensors":
        try:
            state = load_file(str(path))
            with safe_open(str(path), "pt") as fh:
                header = fh.metadata() or {}
        except (SafetensorError, OSError, ValueError) as exc:
            raise CvdError(f"cannot read weights {path}: {exc}", hint="the file is corrupt or not a safetensors file")
        expected = header.get("sha256")
        if expected and state_checksum(state) != expected:
            raise CvdError(f"weights {path} fail their checksum", hint="the file is corrupt; reinstall cvd or retrain")
        meta = json.loads(header.get("metadata", "{}"))
    else:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # weights_only refuses pickled code with a plain Exception subclass
            raise CvdError(f"refusing to load {path}: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}",
                           hint="only plain tensor checkpoints are accepted (safetensors or torch.save of a state dict)")
        state = obj.get("model", obj) if isinstance(obj, dict) else None
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise CvdError(f"{path} does not hold a state dict of tensors", hint="save with torch.save(model.state_dict(), path)")
        meta = obj.get("metadata", {}) if isinstance(obj.get("metadata", {}), dict) else {}
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}, meta


def load_into(model: torch.nn.Module, path: Path) -> dict:
    """Load weights from ``path`` into ``model``; returns the metadata. Weights fine-tuned with an
    edge refiner give the model one (:meth:`cvd.models.base.DepthNet.add_refiner`)."""
    state, meta = read_weights(path)
    from .refine import EdgeRefiner
    channels = EdgeRefiner.channels_in(state)
    if channels and hasattr(model, "add_refiner") and model.refiner is None:
        model.add_refiner(channels)
    arch = meta.get("architecture")
    if arch and arch != type(model).__name__:
        raise CvdError(f"weights {path} are for {arch}, not {type(model).__name__}",
                       hint="pass the --prior these weights were trained for (see their metadata)")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise CvdError(f"weights {path} do not fit {type(model).__name__}: {first}",
                       hint="the checkpoint was made for another architecture")
    return meta
