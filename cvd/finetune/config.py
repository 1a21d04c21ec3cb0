"""Settings of the fine-tuning stage (:class:`FinetuneConfig`) and the fixed limits its checks refer to."""

from __future__ import annotations

from dataclasses import dataclass

from ..device import PRECISIONS
from ..errors import CvdError

TRAINABLE = ("all", "decoders")
# The bound acts only beyond this multiple of the frame's median triangulated depth: nearer
# untrusted pixels (depth edges, blur) keep the fitted prior. On the shaky rendered room (seed
# 605) the bound without this limit made the untrusted pixels' target worse (AbsRel 0.17 -> 0.25
# at 3.4-4.5 m); with it, indoor clips are unchanged and street keeps its gain.
FAR_MIN_RATIO = 2.0


@dataclass
class FinetuneConfig:
    """epochs: passes over the kept pairs (0: warm start only); pairs_per_batch:
    pairs per optimiser step (their frames share one forward pass); epoch_min_gap: the epochs
    train on the kept pairs at least this many frames apart (1: all, as in the paper; see
    :func:`epoch_pair_ids`); the loss evaluations in the report use all of them; resolution:
    working size as a fraction of the depth resolution; train: "all" or
    "decoders" (encoder frozen); lambda_disparity: weight of the disparity loss;
    robust_px: scale of the robust penalty in pixels (0: plain losses, as in
    the paper); min_valid_fraction: pairs with less valid flow are dropped;
    warm_start_steps: steps fitting the triangulated depth before the epochs
    (0: start from the prior); warm_start_steps_per_frame: at most this many steps per frame
    of the clip (0: no such cap), a speed lever for short clips (see :func:`warm_start_step_count`);
    warm_start_batch: frames per warm-start step;
    warm_start_lr: peak Adam learning rate of the warm start (``lr`` is the epochs'; times the
    prior's ``warm_start_lr_scale``, 1/3 for lapdepth-lite), reached
    after a linear warm-up over the first tenth of the steps and decayed by a cosine to 5 %;
    min_parallax_deg / min_views / max_spread / triangulation_max_gap: which
    triangulated pixels are trusted (parallax per pair, estimates per pixel,
    spread of their depths around the median, largest pair gap used); far_sigma_px: flow noise (pixels
    of the flow) behind the far-field bound on untrusted pixels (0: off), which keeps them at least as
    far as their flow allows (the least-squares inverse depth plus far_sigmas standard deviations),
    up to far_max_ratio x the frame's median triangulated depth (see
    :func:`far_field_bound`); fit_max_std: untrusted pixels whose least-squares inverse depth over
    all their pairs (:func:`far_field_inverse_depth`) has a standard deviation below this share of
    it take that depth as a trusted target (0: off); fill_lambda / fill_sigma_color: smoothness
    and colour scale (0-255) of the image-guided fill of untrusted pixels from trusted ones
    (:func:`guided_fill`; 0: the fitted prior alone); prior_weight: warm-start weight of untrusted pixels;
    fuse_max_gap / fuse_tolerance / fuse_rounds: the written depth of each frame is averaged with
    its neighbours' at gaps 1, 2, 4 ... up to fuse_max_gap frames, moved into it with the camera
    poses, where they agree with it within fuse_tolerance (relative; :func:`fuse_views`; 0: off),
    and that fuse_rounds times over, each round on the previous round's depth;
    edge_steepness: sharpening of depth edges when the working-resolution depth is upsampled
    (:func:`sharpen_depth_edges`; 0: plain bilinear);
    edge_pick_gap / edge_pick_margin: after that, each depth-edge pixel takes its nearer or farther
    neighbourhood's depth where that explains the colours of the frames 1, 2, 4 ... up to
    edge_pick_gap before and after it better by this margin (:func:`pick_edge_depths`; 0: off);
    anchor_weight: sparse-point anchor (log-depth L1 to the SfM points, 0: off);
    smoothness_weight: edge-aware smoothness of disparity (0: off);
    precision: number format of the training passes: "auto" (bfloat16 autocast where the
    device computes it natively, see :func:`cvd.device.native_bf16`; float32 elsewhere), "bf16"
    or "fp32" (evaluation and the written depth are always float32);
    max_flow_residual_px: stop (exit 3) before training when the flow's median residual to the
    SfM geometry exceeds this (:func:`pose_flow_residual`; a wrong reconstruction; 0: no check);
    grad_clip: gradient-norm limit (0: off); diverge_factor: stop when an epoch's loss
    exceeds this times the starting loss; max_saturated: stop when more than this share
    of the depth sits at the network's bounds (the degenerate all-far solution, where the
    disparity loss vanishes)."""

    epochs: int = 3
    lr: float = 1e-4
    pairs_per_batch: int = 4
    epoch_min_gap: int = 2
    resolution: float = 0.34
    train: str = "all"
    lambda_disparity: float = 0.1
    robust_px: float = 2.0
    min_valid_fraction: float = 0.1
    warm_start_steps: int = 1500
    warm_start_steps_per_frame: int = 0
    warm_start_batch: int = 2
    warm_start_lr: float = 3e-3
    min_parallax_deg: float = 0.3
    triangulation_max_gap: int = 8
    min_views: int = 2
    max_spread: float = 0.1
    far_sigma_px: float = 0.2
    far_sigmas: float = 2.0
    far_max_ratio: float = 20.0
    fit_max_std: float = 0.2
    fill_lambda: float = 32.0
    fill_sigma_color: float = 8.0
    prior_weight: float = 0.1
    fuse_max_gap: int = 16
    fuse_tolerance: float = 0.15
    fuse_rounds: int = 4
    edge_steepness: float = 16.0
    edge_pick_gap: int = 4
    edge_pick_margin: float = 0.2
    refine_channels: int = 16
    anchor_weight: float = 0.0
    smoothness_weight: float = 0.0
    precision: str = "auto"
    grad_clip: float = 1.0
    diverge_factor: float = 10.0
    max_saturated: float = 0.5
    max_flow_residual_px: float = 3.0
    seed: int = 0

    def validate(self) -> None:
        if self.train not in TRAINABLE:
            raise CvdError(f"finetune.train must be one of {', '.join(TRAINABLE)}, got {self.train!r}")
        if not 0.1 <= self.resolution <= 1.0:
            raise CvdError(f"finetune.resolution must be in [0.1, 1], got {self.resolution}")
        if self.refine_channels < 0:
            raise CvdError(f"finetune.refine_channels must be >= 0 (0: no edge refiner), got {self.refine_channels}")
        if (self.epochs < 0 or self.warm_start_steps < 0 or self.warm_start_steps_per_frame < 0
                or self.pairs_per_batch < 1 or self.warm_start_batch < 1):
            raise CvdError("finetune.epochs, warm_start_steps and warm_start_steps_per_frame must be >= 0, "
                           "batch sizes >= 1")
        if self.epoch_min_gap < 1:
            raise CvdError(f"finetune.epoch_min_gap must be >= 1 (1: all pairs), got {self.epoch_min_gap}")
        if self.precision not in PRECISIONS:
            raise CvdError(f"finetune.precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        weights = {"anchor_weight": self.anchor_weight, "smoothness_weight": self.smoothness_weight,
                   "prior_weight": self.prior_weight}
        negative = [f"{name} = {value}" for name, value in weights.items() if value < 0]
        if negative:
            raise CvdError(f"finetune loss weights must be >= 0 (0: off), got {', '.join(negative)}")
        if self.fuse_max_gap < 0 or not 0 < self.fuse_tolerance < 1 or self.fuse_rounds < 1:
            raise CvdError(f"finetune.fuse_max_gap must be >= 0, fuse_tolerance between 0 and 1 and fuse_rounds "
                           f">= 1, got {self.fuse_max_gap}, {self.fuse_tolerance} and {self.fuse_rounds}",
                           hint="the defaults are fuse_max_gap = 16 (0 turns the fusion off), fuse_tolerance = 0.15 "
                                "and fuse_rounds = 4")
        if self.edge_steepness < 0:
            raise CvdError(f"finetune.edge_steepness must be >= 0 (0: plain bilinear upsampling), got "
                           f"{self.edge_steepness}", hint="the default is 16")
        if self.edge_pick_gap < 0 or not 0 <= self.edge_pick_margin < 1:
            raise CvdError(f"finetune.edge_pick_gap must be >= 0 (0: off) and edge_pick_margin in [0, 1), got "
                           f"{self.edge_pick_gap} and {self.edge_pick_margin}",
                           hint="the defaults are edge_pick_gap = 4 and edge_pick_margin = 0.2")
        if self.fill_lambda < 0 or self.fill_sigma_color <= 0:
            raise CvdError(f"finetune.fill_lambda must be >= 0 and fill_sigma_color > 0, got {self.fill_lambda} "
                           f"and {self.fill_sigma_color}", hint="the defaults are fill_lambda = 32 (0 turns the fill "
                           "off) and fill_sigma_color = 8")
        if self.max_flow_residual_px < 0:
            raise CvdError(f"finetune.max_flow_residual_px must be >= 0 (0: no camera check), got "
                           f"{self.max_flow_residual_px}", hint="the default is 3 px")
        if self.far_sigma_px < 0 or self.far_sigmas < 0 or self.far_max_ratio <= FAR_MIN_RATIO:
            raise CvdError(f"finetune.far_sigma_px and far_sigmas must be >= 0 and finetune.far_max_ratio above "
                           f"{FAR_MIN_RATIO:g}, got {self.far_sigma_px}, {self.far_sigmas} and {self.far_max_ratio}",
                           hint="the defaults are far_sigma_px = 0.2, far_sigmas = 2 and far_max_ratio = 20")
        if self.fit_max_std < 0:
            raise CvdError(f"finetune.fit_max_std must be >= 0 (0: off), got {self.fit_max_std}",
                           hint="it is a share of each pixel's least-squares inverse depth, e.g. 0.2")
