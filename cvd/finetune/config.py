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
    """Test-time training of the prior on the clip: a warm start on triangulated depth, epochs of the CVD
    losses over the pairs, then post-processing of the written depth, with guards that stop a bad run."""

    # warm start: fitting flow-triangulated depth before the epochs
    warm_start_steps: int = 1500
    """Steps fitting the triangulated depth before the epochs (0: start from the prior)."""
    warm_start_steps_per_frame: int = 0
    """At most this many warm-start steps per frame of the clip (0: no such cap), a speed lever for short
    clips (see :func:`warm_start_step_count`)."""
    warm_start_batch: int = 2
    """Frames per warm-start step."""
    warm_start_lr: float = 3e-3
    """Peak Adam learning rate of the warm start (``lr`` is the epochs'; times the prior's
    ``warm_start_lr_scale``, 1/3 for lapdepth-lite), reached after a linear warm-up over the first tenth
    of the steps and decayed by a cosine to 5 %."""
    min_parallax_deg: float = 0.3
    """Triangulated pixels are trusted only from pairs with at least this much parallax."""
    triangulation_max_gap: int = 8
    """Largest pair gap used for triangulation."""
    min_views: int = 2
    """Estimates a triangulated pixel needs, agreeing within ``max_spread``, to be trusted."""
    max_spread: float = 0.1
    """Relative spread of those estimates' depths around their median within which they agree."""
    far_sigma_px: float = 0.2
    """Flow noise (pixels of the flow) behind the far-field bound on untrusted pixels, which keeps them at
    least as far as their flow allows (:func:`far_field_bound`; 0: off)."""
    far_sigmas: float = 2.0
    """The far-field bound is the least-squares inverse depth plus this many standard deviations."""
    far_max_ratio: float = 20.0
    """The far-field bound is capped at this multiple of the frame's median triangulated depth."""
    fit_max_std: float = 0.2
    """Untrusted pixels whose least-squares inverse depth over all their pairs
    (:func:`far_field_inverse_depth`) has a standard deviation below this share of it take that depth as
    a trusted target (0: off)."""
    fill_lambda: float = 32.0
    """Smoothness of the image-guided fill of untrusted pixels from trusted ones (:func:`guided_fill`; 0:
    the fitted prior alone)."""
    fill_sigma_color: float = 8.0
    """Colour scale (0-255) of that fill: pixels whose colours differ by much more do not share depth."""
    prior_weight: float = 0.1
    """Warm-start weight of untrusted pixels."""

    # epochs and their objective (resolution, network, precision and seed hold for the warm start too)
    epochs: int = 3
    """Passes over the kept pairs (0: warm start only)."""
    lr: float = 1e-4
    """Adam learning rate of the epochs."""
    pairs_per_batch: int = 4
    """Pairs per optimiser step (their frames share one forward pass)."""
    epoch_min_gap: int = 2
    """The epochs train on the kept pairs at least this many frames apart (1: all, as in the paper; see
    :func:`epoch_pair_ids`); the loss evaluations in the report use all of them."""
    resolution: float = 0.34
    """Working size as a fraction of the depth resolution."""
    train: str = "all"
    """"all", or "decoders" (encoder frozen)."""
    refine_channels: int = 16
    """Width of the edge refiner trained with the network at the working resolution (0: none, the paper's
    network)."""
    lambda_disparity: float = 0.1
    """Weight of the disparity loss."""
    robust_px: float = 2.0
    """Scale of the robust penalty in pixels (0: plain losses, as in the paper)."""
    min_valid_fraction: float = 0.1
    """Pairs with less valid flow are dropped."""
    anchor_weight: float = 0.0
    """Sparse-point anchor: log-depth L1 to the SfM points (0: off)."""
    smoothness_weight: float = 0.0
    """Edge-aware smoothness of disparity (0: off)."""
    precision: str = "auto"
    """Number format of the training passes: "auto" (bfloat16 autocast where the CPU (AMX, AVX512-BF16) or
    GPU computes it natively, see :func:`cvd.device.native_bf16`; float32 elsewhere), "bf16" or "fp32"
    (evaluation and the written depth are always float32)."""
    seed: int = 0
    """Seed of the pair order and the initial state."""

    # post-processing of the written depth
    edge_steepness: float = 16.0
    """Sharpening of depth edges when the working-resolution depth is upsampled
    (:func:`sharpen_depth_edges`; 0: plain bilinear)."""
    edge_pick_gap: int = 4
    """After that, each depth-edge pixel takes its nearer or farther neighbourhood's depth where that
    explains the colours of the frames 1, 2, 4 ... up to this many before and after it better
    (:func:`pick_edge_depths`; 0: off)."""
    edge_pick_margin: float = 0.2
    """A nearer or farther depth replaces an edge pixel's own only where its colour difference is under
    (1 - this) times the own depth's."""
    fuse_max_gap: int = 16
    """The written depth of each frame is averaged with its neighbours' at gaps 1, 2, 4 ... up to this
    many frames, moved into it with the camera poses, where they agree (:func:`fuse_views`; 0: off)."""
    fuse_tolerance: float = 0.15
    """Relative depth difference up to which a neighbour's depth counts as the same surface in the fusion."""
    fuse_rounds: int = 4
    """Rounds of the fusion, each on the previous round's depth."""

    # windows: clips with more keyframes than one fine-tuning holds (:mod:`cvd.finetune.windows`)
    window_frames: int = 300
    """Keyframes fine-tuned together; a clip with more is fine-tuned in windows of this many, in turn, each
    from the previous window's weights, on the pairs inside it (0: one window whatever the clip's length).
    Fine-tuning's memory grows with the window, not the clip."""
    window_overlap: int = 32
    """Keyframes that consecutive windows share at least; their depth fades from one window's to the next's
    over them."""

    # guards: checks that stop a run going wrong
    max_flow_residual_px: float = 3.0
    """Stop (exit 3) before training when the flow's median residual to the SfM geometry exceeds this
    (:func:`pose_flow_residual`; a wrong reconstruction; 0: no check)."""
    grad_clip: float = 1.0
    """Gradient-norm limit (0: off)."""
    diverge_factor: float = 10.0
    """Stop (exit 3) when an epoch's loss exceeds this times the starting loss."""
    max_saturated: float = 0.5
    """Stop (exit 3) when more than this share of the depth sits at the network's bounds (the degenerate
    all-far solution, where the disparity loss vanishes)."""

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
        if self.window_frames < 0 or (self.window_frames > 0 and not 0 <= 2 * self.window_overlap < self.window_frames):
            raise CvdError(f"finetune.window_frames must be >= 0 (0: one window) and window_overlap under half of it, "
                           f"got {self.window_frames} and {self.window_overlap}",
                           hint="the defaults are window_frames = 300 and window_overlap = 32")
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
