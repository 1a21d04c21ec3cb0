import os

import numpy as np
import pytest
import torch

from cvd.errors import CvdError
from cvd.models.base import depth_to_disparity, disparity_to_depth
from cvd.models.pydnet import PyDNet
from cvd.models.weights import load_into, read_weights, save_weights
from cvd.train_prior import SyntheticViews, supervised_loss
from tests.helpers import adam_losses


def test_parameter_count_and_multiscale_outputs():
    net = PyDNet()
    n = sum(p.numel() for p in net.parameters())
    assert 1.8e6 <= n <= 2.2e6
    outs = net(torch.rand(2, 3, 128, 192))
    assert [tuple(o.shape[-2:]) for o in outs] == [(128 // 2**k, 192 // 2**k) for k in range(1, 7)]
    assert all(((o > 0) & (o < 1)).all() for o in outs)


def test_any_input_size_and_depth_mapping():
    net = PyDNet().eval()
    with torch.no_grad():
        d = net.predict_depth(torch.rand(1, 3, 77, 130))
    assert d.shape == (1, 77, 130)
    assert (d >= 0.1 - 1e-4).all() and (d <= 100 + 1e-3).all()
    x = torch.tensor([0.5, 2.0, 30.0])
    torch.testing.assert_close(disparity_to_depth(depth_to_disparity(x)), x)


def test_weights_round_trip_with_metadata(tmp_path):
    net = PyDNet()
    save_weights(net, tmp_path / "w.safetensors", {"steps": 3})
    other = PyDNet()
    meta = load_into(other, tmp_path / "w.safetensors")
    assert meta["steps"] == 3
    for a, b in zip(net.state_dict().values(), other.state_dict().values()):
        torch.testing.assert_close(a.half().float(), b)


def test_edge_refiner_starts_as_the_identity_and_trains():
    torch.manual_seed(0)
    model = PyDNet()
    images = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        before = model.predict_disparity(images)
    model.add_refiner(8)
    after = model.predict_disparity(images)
    torch.testing.assert_close(after, before, rtol=0, atol=1e-6)
    (after - 0.5).abs().mean().backward()
    assert float(model.refiner.body[-1].weight.grad.abs().sum()) > 0  # the zero layer still learns
    assert all(p.grad is not None for p in model.encoder.parameters())


def test_weights_fine_tuned_with_a_refiner_load_back_with_it(tmp_path):
    torch.manual_seed(0)
    model = PyDNet()
    model.add_refiner(8)
    torch.nn.init.normal_(model.refiner.body[-1].weight, std=0.5)  # a refiner that changes the output
    path = tmp_path / "finetuned.safetensors"
    save_weights(model, path, {"architecture": "PyDNet"})
    fresh = PyDNet()
    load_into(fresh, path)
    assert fresh.refiner is not None and fresh.refiner.body[0].out_channels == 8
    images = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        expected = model.predict_disparity(images)
        torch.testing.assert_close(fresh.predict_disparity(images), expected, rtol=0, atol=2e-3)
        fresh.refiner = None
        assert float((fresh.predict_disparity(images) - expected).abs().max()) > 2e-2  # the refiner matters


def test_corrupt_and_mismatched_weights_give_clear_errors(tmp_path):
    path = tmp_path / "w.safetensors"
    save_weights(PyDNet(), path, {})
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF
    (tmp_path / "bad.safetensors").write_bytes(bytes(data))
    with pytest.raises(CvdError, match="checksum"):
        read_weights(tmp_path / "bad.safetensors")
    (tmp_path / "trunc.safetensors").write_bytes(bytes(data[:50]))
    with pytest.raises(CvdError, match="cannot read"):
        read_weights(tmp_path / "trunc.safetensors")
    torch.save({"conv.weight": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(CvdError, match="do not fit"):
        load_into(PyDNet(), tmp_path / "other.pt")
    with pytest.raises(CvdError, match="not found"):
        read_weights(tmp_path / "missing.pt")


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickle_carrying_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    torch.save({"model": _Payload(str(marker))}, tmp_path / "evil.pt")
    with pytest.raises(CvdError, match="refusing"):
        read_weights(tmp_path / "evil.pt")
    assert not marker.exists()


def test_one_training_step_on_synthetic_views_lowers_the_loss():
    torch.manual_seed(0)
    images, depths = SyntheticViews(seed=1, width=128, height=64, views_per_scene=4, pool=1).batch(2)
    net = PyDNet()
    losses = adam_losses(net.parameters(), lambda: supervised_loss(net(images), depths), 8)
    assert losses[-1] < 0.8 * losses[0]


def test_predict_writes_a_result_folder(tmp_path, room_clip):
    import json
    import subprocess
    import sys

    weights = tmp_path / "w.safetensors"
    save_weights(PyDNet(), weights, {"note": "untrained"})
    out = tmp_path / "pred"
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "predict", str(room_clip.frames_dir), "--out", str(out),
                        "--weights", str(weights), "--quiet"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    cams = json.loads((out / "cameras.json").read_text())
    assert len(cams["frames"]) == 20 and not cams["frames"][0]["registered"]
    assert json.loads((out / "report.json").read_text())["status"] == "complete"
    from cvd.result import ResultFolder
    res = ResultFolder(out)
    d = res.read_depth("000000")
    assert d.shape == (cams["height"], cams["width"]) and (d > 0).all()
    single = sorted(room_clip.frames_dir.glob("*.png"))[0]
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "predict", str(single), "--out", str(tmp_path / "one"),
                        "--weights", str(weights), "--quiet"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([sys.executable, "-m", "cvd.cli", "predict", str(single), "--out", str(tmp_path / "bad"),
                        "--weights", str(tmp_path / "nope.pt")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "weights file not found" in p.stderr and "Traceback" not in p.stderr


def test_shipped_weights_order_depth_on_a_rendered_frame(tmp_path):
    """The default weights load (checksum verified) and get near/far right on an unseen street view."""
    from cvd.prior import load_prior, predict_depth
    from cvd.synth import SynthConfig, render_clip

    model, meta = load_prior(None)
    assert meta["architecture"] == "PyDNet" and meta["data"] == "synthetic"
    clip = render_clip(SynthConfig(scene="street", frames=2, width=384, height=224, seed=4242), tmp_path / "s",
                       progress=False)
    name = clip.read_cameras().frames[0].name
    gt = clip.read_depth(name)
    pred = predict_depth(model, [clip.read_frame(name)])[0]
    fifth = gt.shape[0] // 5
    assert (1 / gt[-fifth:]).mean() > (1 / gt[:fifth]).mean()  # the property holds in the ground truth ...
    assert (1 / pred[-fifth:]).mean() > (1 / pred[:fifth]).mean()  # ... and in the prediction
    ranks = lambda a: np.argsort(np.argsort(a.ravel()))
    assert np.corrcoef(ranks(pred), ranks(gt))[0, 1] > 0.5
