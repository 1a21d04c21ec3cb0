"""The alternative priors (FastMDE-style, Laplacian-pyramid), their registry and ONNX export."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from cvd.errors import CvdError
from cvd.models import PRIORS, build_prior
from cvd.models.base import freeze_batch_norm
from cvd.models.onnx_export import export_onnx, onnx_max_difference
from cvd.models.weights import DEFAULT_WEIGHTS, load_into, save_weights
from cvd.prior import load_prior
from cvd.train_prior import SyntheticViews, supervised_loss
from tests.helpers import adam_losses


@pytest.mark.parametrize("name, low, high", [("fastmde", 0.9 * 4.1e6, 1.1 * 4.1e6), ("lapdepth-lite", 1e6, 6e6)])
def test_parameter_counts(name, low, high):
    n = sum(p.numel() for p in build_prior(name).parameters())
    assert low <= n <= high


@pytest.mark.parametrize("name", list(PRIORS))
def test_outputs_follow_the_prior_interface(name):
    net = build_prior(name)
    outs = net(torch.rand(2, 3, 128, 192))
    assert len(outs) >= 4
    assert [tuple(o.shape) for o in outs[:4]] == [(2, 1, 128 // 2**k, 192 // 2**k) for k in range(1, 5)]
    assert all(((o > 0) & (o < 1)).all() for o in outs)
    with torch.no_grad():
        assert net.eval().predict_depth(torch.rand(1, 3, 77, 130)).shape == (1, 77, 130)


def test_laplacian_decoder_adds_residuals_to_the_coarser_level():
    net = build_prior("lapdepth-lite").eval()
    for head in net.heads[1:]:  # no residual above the coarsest level: every level equals the upsampled layout
        torch.nn.init.zeros_(head.weight)
        torch.nn.init.zeros_(head.bias)
    with torch.no_grad():
        outs = net(torch.rand(1, 3, 128, 192))
    coarse = torch.nn.functional.interpolate(torch.logit(outs[3]), size=outs[0].shape[-2:], mode="bilinear")
    finest_from_coarse = torch.sigmoid(torch.nn.functional.interpolate(
        torch.nn.functional.interpolate(torch.nn.functional.interpolate(
            torch.logit(outs[3]), size=outs[2].shape[-2:], mode="bilinear"), size=outs[1].shape[-2:], mode="bilinear"),
        size=outs[0].shape[-2:], mode="bilinear"))
    torch.testing.assert_close(outs[0], finest_from_coarse, atol=1e-5, rtol=0)
    assert outs[3].std() > 0 and not torch.allclose(torch.sigmoid(coarse), outs[0].new_full(outs[0].shape, 0.5))


@pytest.mark.parametrize("name", ["fastmde", "lapdepth-lite"])
def test_supervised_steps_lower_the_loss(name):
    torch.manual_seed(0)
    images, depths = SyntheticViews(seed=3, width=128, height=64, views_per_scene=4, pool=1).batch(2)
    net = build_prior(name)
    losses = adam_losses(net.parameters(), lambda: supervised_loss(net(images), depths), 6)
    assert losses[-1] < 0.9 * losses[0]


def test_fine_tuning_keeps_batch_norm_statistics():
    net = build_prior("fastmde").train()
    freeze_batch_norm(net)
    net.eval().train()  # fine-tuning switches modes around every evaluation; the freeze must survive it
    assert not any(m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    before = {k: v.clone() for k, v in net.state_dict().items() if "running" in k}
    net(torch.rand(2, 3, 64, 96))[0].mean().backward()
    after = net.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())
    assert any(p.grad is not None for p in net.encoder.parameters())  # the convolutions still learn


def test_weights_of_another_prior_are_refused_by_name(tmp_path):
    path = tmp_path / "f.safetensors"
    net = build_prior("fastmde")
    save_weights(net, path, {"architecture": type(net).__name__})
    with pytest.raises(CvdError, match="are for FastMDE, not PyDNet"):
        load_prior(path, name="pydnet")
    model, meta = load_prior(path, name="fastmde")
    assert meta["architecture"] == "FastMDE" and not model.training
    with pytest.raises(CvdError, match="no default weights for the lapdepth-lite prior"):
        load_prior(None, name="lapdepth-lite")


@pytest.mark.parametrize("name", list(PRIORS))
def test_onnx_export_matches_pytorch(tmp_path, name):
    torch.manual_seed(1)
    net = build_prior(name).eval()
    if name == "pydnet":
        load_into(net, DEFAULT_WEIGHTS)
    path = export_onnx(net, tmp_path / f"{name}.onnx", 192, 128)
    assert net.training is False and path.stat().st_size > 1e6
    assert onnx_max_difference(path, net, 192, 128, batch=3) < 1e-4


def test_export_without_onnx_package_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)  # makes ``import onnx`` raise ImportError
    with pytest.raises(CvdError, match="needs the onnx package"):
        export_onnx(build_prior("pydnet"), tmp_path / "x.onnx", 128, 64)
    assert not any(tmp_path.iterdir())


def test_export_model_command(tmp_path):
    out = tmp_path / "onnx" / "pydnet.onnx"
    run = subprocess.run([sys.executable, "-m", "cvd", "export-model", "--onnx", str(out), "--size", "256x128"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "largest depth difference" in run.stdout and out.is_file()
    import onnxruntime

    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    depth = session.run(None, {"image": np.random.default_rng(0).random((2, 3, 128, 256), dtype=np.float32)})[0]
    assert depth.shape == (2, 1, 128, 256) and (depth > 0).all()
    bad = subprocess.run([sys.executable, "-m", "cvd", "export-model", "--prior", "fastmde", "--onnx", str(out)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "hint:" in bad.stderr
