"""What both training loops share (the warm-up + cosine schedule, atomic checkpoints) and the
fine-tuning's checkpointed training state."""

import math

import numpy as np
import pytest
import torch

from cvd.finetune.trainer import Checkpoint, TrainingState
from cvd.training import load_checkpoint, save_checkpoint, warmup_cosine


def test_warmup_cosine_rises_linearly_then_falls_to_five_percent():
    assert [warmup_cosine(s, 100, 4, peak=2.0) for s in range(4)] == [0.5, 1.0, 1.5, 2.0]
    assert warmup_cosine(4, 100, 4, decay_start=4, peak=2.0) == 2.0  # the cosine starts at the peak
    assert warmup_cosine(99, 100, 4, decay_start=4, peak=2.0) == pytest.approx(0.1, rel=0.01)
    assert warmup_cosine(500, 100, 4, decay_start=4, peak=2.0) == pytest.approx(0.1)  # past the end: the floor
    # decay_start 0: the cosine spans all steps, the warm-up covers its start
    assert warmup_cosine(50, 100, 10) == pytest.approx(0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi / 2)))


def test_a_checkpoint_stopped_while_writing_leaves_the_last_one_whole(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"step": 1, "weights": torch.ones(3)})
    real_save = torch.save

    def interrupted(obj, f):
        real_save({"step": "half"}, f)
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"step": 2, "weights": torch.zeros(3)})
    saved = load_checkpoint(path, "cpu")
    assert saved["step"] == 1 and torch.equal(saved["weights"], torch.ones(3))


def test_the_training_state_resumes_from_its_checkpoint_and_only_from_one_of_its_key(tmp_path):
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    state = TrainingState.start(0)
    state.phase, state.done, state.lr_scale, state.restarts = "warm_start", 200, 1 / 3, 1
    state.history.append({"phase": "prior", "losses": {"total": 0.5}})
    checkpoint = Checkpoint(tmp_path / "checkpoint.pt", "key-a")
    assert checkpoint.read("cpu") is None  # no file yet
    checkpoint.save(model, opt, state)
    assert Checkpoint(checkpoint.path, "key-b").read("cpu") is None  # other inputs or settings
    fresh = torch.nn.Linear(3, 1)
    fresh_opt = torch.optim.Adam(fresh.parameters(), lr=1e-3)
    resumed = TrainingState.resume(checkpoint.read("cpu"), 0, fresh, fresh_opt)
    assert (resumed.phase, resumed.done, resumed.lr_scale, resumed.restarts, resumed.resumed) == \
        ("warm_start", 200, 1 / 3, 1, True)
    assert resumed.history == state.history and not TrainingState.start(0).resumed
    assert all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), model.state_dict().values()))
    assert torch.equal(fresh_opt.state_dict()["state"][0]["step"], torch.tensor(1.0))
    # the resumed batches are drawn from a generator seeded by where the run stands
    assert resumed.rng.integers(1 << 30) == np.random.default_rng([0, 200, 1]).integers(1 << 30)
    checkpoint.path.write_bytes(b"not a checkpoint")
    assert checkpoint.read("cpu") is None
