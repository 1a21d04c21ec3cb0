"""Training of the fine-tuning stage: the warm start that fits the network to the triangulated
targets, the geometric epochs over the pairs, the guards that stop a diverging run, and the
checkpointed state that lets a rerun continue where the last one stopped."""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..device import task_threads
from ..errors import EXIT_RECONSTRUCTION, CvdError
from ..models.base import MAX_DISP, MIN_DISP, DepthNet, freeze_batch_norm
from ..prior import PriorConfig, load_prior
from ..progress import progress_bar
from ..training import load_checkpoint, save_checkpoint, warmup_cosine
from .clip import ClipTensors
from .config import FinetuneConfig
from .objective import anchor_loss, evaluate_losses, network_depth, pair_losses, smoothness_loss
from .targets import FlowDepthFit, triangulated_targets

CHECKPOINT_EVERY = 100  # warm-start steps between checkpoints (each epoch is one)


@dataclass
class TrainingState:
    """Where a fine-tuning run stands; a checkpoint holds it with the weights and the optimiser."""

    rng: np.random.Generator  # draws the batches; not saved: a resumed run draws anew
    phase: str = "warm_start"  # "warm_start", then "epochs"
    done: int = 0  # warm-start steps or epochs done in this phase
    history: list[dict] = field(default_factory=list)  # a record per finished phase and epoch, "prior" first
    lr_scale: float = 1.0  # the loss-spike guard's cut of the warm start's learning rate
    restarts: int = 0  # the guard's rollbacks so far
    resumed: bool = False  # whether the run continues from a checkpoint

    @classmethod
    def start(cls, seed: int) -> "TrainingState":
        return cls(np.random.default_rng(seed))

    @classmethod
    def resume(cls, saved: dict, seed: int, model: DepthNet, opt: torch.optim.Optimizer) -> "TrainingState":
        """The run a checkpoint holds (:meth:`Checkpoint.read`); its weights and optimiser state go
        into ``model`` and ``opt``, its batches are drawn anew, deterministically."""
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        done, history = int(saved["done"]), json.loads(saved["history"])
        return cls(np.random.default_rng([seed, done, len(history)]), saved["phase"], done, history,
                   saved.get("lr_scale", 1.0), saved.get("restarts", 0), resumed=True)


@dataclass(frozen=True)
class Checkpoint:
    """The stage's checkpoint file; ``key``: the stage's cache key, so that a checkpoint of other
    inputs or settings is not resumed."""

    path: Path
    key: str

    def read(self, device) -> dict | None:
        """The saved run when the file holds one of this key, else None."""
        if not self.path.is_file():
            return None
        try:
            saved = load_checkpoint(self.path, device)
            return saved if saved.get("key") == self.key else None
        except Exception:  # unreadable (cut short, another version): the run starts afresh
            return None

    def save(self, model: DepthNet, opt, state: TrainingState) -> None:
        save_checkpoint(self.path, {"key": self.key, "model": model.state_dict(), "optimizer": opt.state_dict(),
                                    "phase": state.phase, "done": state.done, "history": json.dumps(state.history),
                                    "lr_scale": state.lr_scale, "restarts": state.restarts})


@dataclass
class TrainingSetup:
    """What the phases train: the network, its trainable parameters and optimiser, on the clip."""

    model: DepthNet
    params: list[torch.nn.Parameter]
    opt: torch.optim.Optimizer
    clip: ClipTensors
    scale: float  # SfM units per unit of the network's depth
    dtype: torch.dtype | None  # autocast dtype of the training passes (None: float32)
    cfg: FinetuneConfig

    def set_lr(self, value: float) -> None:
        for group in self.opt.param_groups:
            group["lr"] = value

    def losses(self) -> dict:
        """The network's losses over all kept pairs (:func:`evaluate_losses`)."""
        return evaluate_losses(self.model, self.clip, self.scale, self.cfg)


def trainable_prior(prior_cfg: PriorConfig, cfg: FinetuneConfig, device) -> tuple[DepthNet, list, torch.optim.Adam]:
    """The prior network in training mode, with the edge refiner added when ``refine_channels`` is
    set, its trainable parameters (``train``) and their Adam optimiser at ``lr``."""
    torch.manual_seed(cfg.seed)  # the refiner's initial weights
    model, _ = load_prior(prior_cfg.weights, device, prior_cfg.name)
    model.train()
    if cfg.refine_channels > 0 and model.refiner is None:
        model.add_refiner(cfg.refine_channels)
    freeze_batch_norm(model)  # PyD-Net has none; the MobileNet priors keep their training statistics
    if cfg.train == "decoders":
        for p in model.encoder.parameters():
            p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    return model, params, adam(params, cfg)


def adam(params: list[torch.nn.Parameter], cfg: FinetuneConfig) -> torch.optim.Adam:
    """A fresh Adam optimiser of ``params`` at the epochs' rate ``lr``."""
    return torch.optim.Adam(params, lr=cfg.lr, fused=True)


def saturated_share(depth: torch.Tensor, scale: float) -> float:
    """Share of (B, H, W) depth within 5 % of the bounds of ``scale * disparity_to_depth``."""
    near, far = scale / (MIN_DISP + (MAX_DISP - MIN_DISP)), scale / MIN_DISP
    return float(((depth > 0.95 * far) | (depth < 1.05 * near)).float().mean())


class LossSpikeGuard:
    """Rolls an optimisation back when its loss climbs.

    The mean loss of each window of ``window`` steps is compared with the best window's. Above
    ``factor`` times it, the model and optimiser return to their state at the end of the best
    window and ``lr_scale`` drops to a third; after ``max_restarts`` such returns the run stops.
    (The rendered orbit 622 took the warm start's peak rate of 3e-3 badly: its loss rose from
    0.15 to 1.6 over 150 steps and the network's output saturated for good. Healthy warm starts
    swing by up to 1.6x between windows while the rate is high, e.g. room 621.)"""

    def __init__(self, model, opt, lr_scale: float = 1.0, restarts: int = 0, window: int = 25,
                 factor: float = 3.0, max_restarts: int = 3):
        self.model, self.opt, self.lr_scale = model, opt, lr_scale
        self.window, self.factor, self.max_restarts = window, factor, max_restarts
        self.losses: list[float] = []
        self.best, self.saved, self.restarts = math.inf, None, restarts

    def update(self, loss: float, done: int) -> int:
        """Record the loss of the step that made ``done`` steps; returns the step count to go on from."""
        self.losses.append(loss)
        if len(self.losses) < self.window:
            return done
        mean, self.losses = sum(self.losses) / self.window, []
        if mean < self.best:
            self.best = mean
            self.saved = (copy.deepcopy(self.model.state_dict()), copy.deepcopy(self.opt.state_dict()), done)
        elif mean > self.factor * self.best and self.saved is not None:
            if self.restarts == self.max_restarts:
                raise _diverged(f"the warm-start loss climbed again ({mean:.3g} against {self.best:.3g}) after "
                                f"{self.restarts} restarts at lower learning rates")
            self.restarts += 1
            self.lr_scale /= 3
            state, opt_state, done = self.saved
            self.model.load_state_dict(state)
            self.opt.load_state_dict(copy.deepcopy(opt_state))  # the optimiser updates its state in place
        return done


FULL_RATE_STEPS = 150  # shorter warm starts get a proportionally lower peak learning rate


def warm_start_step_count(cfg: FinetuneConfig, frames: int) -> int:
    """The warm start's steps for a clip of ``frames`` frames: ``warm_start_steps``, at most
    ``warm_start_steps_per_frame`` per frame when that is set. Off by default: a third of the
    steps served the rendered 12-frame clips but cost one real 16-frame clip 10 % AbsRel
    (docs/notes/2026-12-22-warm-start-steps.md)."""
    if cfg.warm_start_steps_per_frame <= 0:
        return cfg.warm_start_steps
    return min(cfg.warm_start_steps, cfg.warm_start_steps_per_frame * frames)


def warm_start_lr(step: int, steps: int, peak: float) -> float:
    """Learning rate of warm-start step ``step`` of ``steps``: linear warm-up over the first
    tenth, then a cosine decay from the peak to 5 % of it (:func:`cvd.training.warmup_cosine`). The peak is ``peak`` from
    ``FULL_RATE_STEPS`` steps on and proportionally lower below: a short warm start at a high
    rate leaves the network far from both the prior and its targets."""
    peak = peak * min(1.0, steps / FULL_RATE_STEPS)
    warmup = max(1, steps // 10)
    return warmup_cosine(step, steps, warmup, decay_start=warmup, peak=peak)


def _step(loss: torch.Tensor, opt, params, cfg: FinetuneConfig, where: str) -> None:
    """One optimiser step on ``loss``, refusing a non-finite one."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    _apply_gradients(loss, opt, params, cfg, where)


def _apply_gradients(loss: torch.Tensor, opt, params, cfg: FinetuneConfig, where: str) -> None:
    """The optimiser step on the gradients in ``params``' ``.grad``, clipped; refuses a non-finite ``loss``."""
    if not torch.isfinite(loss):
        raise _diverged(f"non-finite loss {where}")
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    opt.step()


def frames_backward(frame_loss: Callable[[torch.Tensor], torch.Tensor], idx: torch.Tensor, params: list,
                    pool: ThreadPoolExecutor | None) -> torch.Tensor:
    """The mean of ``frame_loss`` (a mean over the pixels of the frames it is given) over the frames
    ``idx``, its gradient written to ``params``' ``.grad``. With a ``pool`` each frame's forward and
    backward pass runs in a thread of it and the gradients are summed: the same loss and gradient
    as one pass over all frames (:func:`cvd.device.task_threads` says why)."""
    if pool is None:
        loss = frame_loss(idx)
        for p in params:
            p.grad = None
        loss.backward()
        return loss.detach()

    def one(k: int) -> tuple[torch.Tensor, tuple]:
        loss = frame_loss(idx[k:k + 1]) / len(idx)
        return loss.detach(), torch.autograd.grad(loss, params, allow_unused=True)

    parts = list(pool.map(one, range(len(idx))))
    for n, p in enumerate(params):
        p.grad = None
        for _, grads in parts:
            if grads[n] is not None:  # summed in the parameter's own memory layout, as fused Adam reads it
                p.grad = torch.zeros_like(p) if p.grad is None else p.grad
                p.grad.add_(grads[n])
    return torch.stack([loss for loss, _ in parts]).sum()


def epoch_pair_ids(pairs: list[tuple[int, int]], min_gap: int) -> np.ndarray:
    """Indices of the pairs ``(i, j)`` the epochs train on: those at least ``min_gap`` frames apart,
    or, where no pair is that far apart, those at the largest gap there is.

    Consecutive frames see a depth error as a small displacement, so their spatial loss says
    little, and the view fusion makes neighbours agree anyway: without the gap-1 pairs (59 of 166
    on 60 frames) the epochs took about 40 % less time, with AbsRel 4-12 % lower on the rendered room,
    orbit and street clips 691-693 (docs/notes/2026-12-18-epoch-min-gap.md)."""
    gaps = np.array([j - i for i, j in pairs])
    return np.flatnonzero(gaps >= min(min_gap, int(gaps.max())))


def _diverged(message: str) -> CvdError:
    return CvdError(f"fine-tuning diverged: {message}",
                    hint="the flow or poses of this clip are unreliable; try the default preset (robust losses), "
                         "a lower finetune.lr, or fewer large-gap pairs (pairs.max_gap); the work folder is kept",
                    code=EXIT_RECONSTRUCTION)


def warm_start_targets(clip: ClipTensors, cfg: FinetuneConfig, fit: FlowDepthFit,
                       state: TrainingState) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The warm start's (N, H, W) target depth and trusted mask (:func:`triangulated_targets`), or
    None when the run has no warm start (left)."""
    if state.phase != "warm_start" or warm_start_step_count(cfg, len(clip.images)) == 0:
        return None
    return triangulated_targets(clip, cfg, fit)


def train(setup: TrainingSetup, state: TrainingState, targets: tuple[torch.Tensor, torch.Tensor] | None,
          checkpoint: Checkpoint, progress: bool) -> None:
    """The run from where ``state`` stands: the losses of the prior, the warm start on ``targets``
    (None: none left), the epochs, the final losses; each recorded in ``state.history``."""
    if not state.history:
        state.history.append({"phase": "prior", "losses": setup.losses()})
    if targets is not None:
        warm_start(setup, state, *targets, checkpoint, progress)
    setup.set_lr(setup.cfg.lr)
    if state.phase == "warm_start":
        state.phase, state.done = "epochs", 0
        checkpoint.save(setup.model, setup.opt, state)
    train_epochs(setup, state, checkpoint, progress)
    state.history.append({"phase": "final", "losses": setup.losses()})


def warm_start(setup: TrainingSetup, state: TrainingState, target: torch.Tensor, trusted: torch.Tensor,
               checkpoint: Checkpoint, progress: bool) -> None:
    """Fit the network's log depth to the (N, H, W) ``target`` by a weighted L1 loss (weight 1 where
    ``trusted``, ``prior_weight`` elsewhere) on ``warm_start_batch`` random frames a step, from step
    ``state.done`` to :func:`warm_start_step_count`, under the loss-spike guard."""
    cfg, clip, model = setup.cfg, setup.clip, setup.model
    weight = torch.where(trusted, 1.0, cfg.prior_weight)
    log_target = torch.log(target.clamp_min(1e-3))
    N = len(clip.images)
    steps = warm_start_step_count(cfg, N)
    guard = LossSpikeGuard(model, setup.opt, state.lr_scale, state.restarts)
    t_phase = time.perf_counter()
    done = state.done
    batch = min(cfg.warm_start_batch, N)

    def frame_loss(idx: torch.Tensor) -> torch.Tensor:
        depth = network_depth(model, clip.images[idx], setup.scale, setup.dtype)
        return (weight[idx] * (torch.log(depth) - log_target[idx]).abs()).mean()

    bar = progress_bar(None, progress, total=steps, initial=done, desc="warm start", unit="step")
    with task_threads(clip.device, batch) as pool:
        while done < steps:
            setup.set_lr(warm_start_lr(done, steps, cfg.warm_start_lr * model.warm_start_lr_scale * guard.lr_scale))
            idx = torch.from_numpy(state.rng.choice(N, size=batch, replace=False)).to(clip.device)
            loss = frames_backward(frame_loss, idx, setup.params, pool)
            _apply_gradients(loss, setup.opt, setup.params, cfg, f"at warm-start step {done}")
            value = loss.item()
            done = guard.update(value, done + 1)
            bar.set_postfix(loss=f"{value:.4f}", refresh=False)  # update() redraws, at the bar's own rate
            bar.update(done - bar.n)
            if done % CHECKPOINT_EVERY == 0 or done == steps:
                state.done, state.lr_scale, state.restarts = done, guard.lr_scale, guard.restarts
                checkpoint.save(model, setup.opt, state)
    bar.close()
    state.history.append({"phase": "warm_start", "losses": setup.losses(),
                          "triangulated_fraction": float(trusted.float().mean()), "restarts": guard.restarts,
                          "lr_scale": guard.lr_scale, "seconds": round(time.perf_counter() - t_phase, 2)})


def train_epochs(setup: TrainingSetup, state: TrainingState, checkpoint: Checkpoint, progress: bool) -> None:
    """The geometric epochs from epoch ``state.done`` on, over the pairs of :func:`epoch_pair_ids` in
    a random order, ``pairs_per_batch`` a step; each epoch checked by :func:`_check_epoch`."""
    cfg = setup.cfg
    epoch_pairs = epoch_pair_ids(setup.clip.pairs, cfg.epoch_min_gap)
    P = len(epoch_pairs)
    steps_per_epoch = math.ceil(P / cfg.pairs_per_batch)
    done = state.done
    bar = progress_bar(None, progress, total=cfg.epochs * steps_per_epoch, initial=done * steps_per_epoch,
                       desc="fine-tune", unit="step")
    while done < cfg.epochs:
        order = epoch_pairs[state.rng.permutation(P)]
        t_phase = time.perf_counter()
        sums = {"spatial": 0.0, "disparity": 0.0, "anchor": 0.0, "smoothness": 0.0, "saturated": 0.0}
        for s in range(steps_per_epoch):
            ids = [int(p) for p in order[s * cfg.pairs_per_batch:(s + 1) * cfg.pairs_per_batch]]
            terms, saturated = _pair_step(setup, ids, f"in epoch {done + 1}")
            for name, value in terms.items():
                sums[name] += value.item() / steps_per_epoch
            sums["saturated"] += saturated / steps_per_epoch
            bar.set_postfix(spatial=f"{terms['spatial'].item():.3f}", disparity=f"{terms['disparity'].item():.3f}",
                            refresh=False)
            bar.update(1)
        done += 1
        epoch_total = sums["spatial"] + cfg.lambda_disparity * sums["disparity"]
        state.history.append({"phase": "epoch", "epoch": done, "train": sums, "train_total": epoch_total,
                              "seconds": round(time.perf_counter() - t_phase, 2)})
        _check_epoch(done, sums, epoch_total, state.history[0]["losses"]["total"], cfg)
        state.done = done
        checkpoint.save(setup.model, setup.opt, state)
    bar.close()


def _pair_step(setup: TrainingSetup, ids: list[int], where: str) -> tuple[dict[str, torch.Tensor], float]:
    """One optimiser step on the pairs ``ids``: the loss terms that are on, and the share of the
    batch's depth at the network's bounds (:func:`saturated_share`)."""
    cfg, clip = setup.cfg, setup.clip
    batch = clip.pair_batch(ids)
    frames = sorted(set(batch.src))
    index = {k: n for n, k in enumerate(frames)}
    idx = torch.tensor(frames, device=clip.device)
    depth = network_depth(setup.model, clip.images[idx], setup.scale, setup.dtype)
    spatial, disparity = pair_losses(depth, index, batch, clip, cfg)
    loss = spatial + cfg.lambda_disparity * disparity
    terms = {"spatial": spatial, "disparity": disparity}
    if cfg.anchor_weight > 0:
        terms["anchor"] = anchor_loss(depth, frames, clip)
        loss = loss + cfg.anchor_weight * terms["anchor"]
    if cfg.smoothness_weight > 0:
        terms["smoothness"] = smoothness_loss(depth, clip.images[idx])
        loss = loss + cfg.smoothness_weight * terms["smoothness"]
    _step(loss, setup.opt, setup.params, cfg, where)
    return terms, saturated_share(depth.detach(), setup.scale)


def _check_epoch(epoch: int, sums: dict[str, float], epoch_total: float, initial_total: float,
                 cfg: FinetuneConfig) -> None:
    """Stop when the epoch's mean loss is over ``diverge_factor`` times the prior's or more than
    ``max_saturated`` of its depth sits at the network's bounds."""
    if epoch_total > cfg.diverge_factor * max(initial_total, 1e-6):
        raise _diverged(f"epoch {epoch} loss {epoch_total:.3g} is over {cfg.diverge_factor:g}x "
                        f"the starting {initial_total:.3g}")
    if sums["saturated"] > cfg.max_saturated:
        raise _diverged(f"in epoch {epoch} {100 * sums['saturated']:.0f} % of the depth sits at the network's "
                        "bounds (the degenerate all-far solution)")
