"""``cvd export-model``: a prior as an ONNX graph for onnxruntime, TensorRT and the like.

The graph takes ``image`` (B, 3, H, W) float32 RGB in [0, 1] at the size it was
exported for (the batch is dynamic) and returns ``depth`` (B, 1, H, W) in network
units (see :mod:`cvd.models.base`); resizing to the network's multiple is inside.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from ..errors import CvdError
from .base import DepthNet, disparity_to_depth

OPSET = 17


class DepthOutput(nn.Module):
    """A prior with the exported interface: (B, 3, H, W) RGB in [0, 1] -> (B, 1, H, W) depth."""

    def __init__(self, prior: DepthNet):
        super().__init__()
        self.prior = prior

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return disparity_to_depth(self.prior.predict_disparity(image))


def export_onnx(prior: DepthNet, path: Path, width: int, height: int) -> Path:
    """Write ``prior`` as ONNX for ``width`` x ``height`` inputs, atomically."""
    try:
        import onnx  # noqa: F401  torch's exporter needs it to write the graph
    except ImportError:
        raise CvdError("exporting ONNX needs the onnx package", hint="pip install 'cvd[onnx]'") from None
    net = DepthOutput(prior).cpu().eval()  # eval on the wrapper: the exporter restores its mode on every child
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
        torch.onnx.export(net, (torch.rand(1, 3, height, width),), str(tmp), input_names=["image"],
                          output_names=["depth"], dynamic_axes={"image": {0: "batch"}, "depth": {0: "batch"}},
                          opset_version=OPSET, dynamo=False)
    os.replace(tmp, path)
    return path


def onnx_max_difference(path: Path, prior: DepthNet, width: int, height: int, batch: int = 2, seed: int = 0) -> float:
    """Largest absolute depth difference between onnxruntime on ``path`` and PyTorch on random images."""
    try:
        import onnxruntime
    except ImportError:
        raise CvdError("checking an ONNX export needs onnxruntime", hint="pip install 'cvd[onnx]', or pass --no-check")
    image = torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(seed))
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    exported = session.run(None, {"image": image.numpy()})[0]
    net = DepthOutput(prior).cpu().eval()
    with torch.no_grad():
        reference = net(image).numpy()
    return float(np.abs(exported - reference).max())
