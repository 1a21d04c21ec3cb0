"""Stage 6: test-time fine-tuning of the prior on one clip (Consistent Video Depth).

Depth is ``scale * disparity_to_depth(net(image))`` in SfM units, so the
sigmoid bounds it to [0.1, 100] x scale. Two phases:

1. Warm start (optional): every pixel is triangulated from its flow in each of
   its pairs with the SfM poses; the per-pixel median over pairs with enough
   parallax is the target where enough pairs agree, the scaled prior elsewhere.
   The network is fitted to that target with an L1 loss on log depth.
2. Geometric epochs over the pairs: spatial + lambda * disparity loss in both
   directions (:func:`cvd.losses.geometric_pair_losses`), optionally with a
   sparse-point anchor and an edge-aware smoothness term.

Pairs whose flow is mostly invalid are dropped; gradients are clipped; a
non-finite loss or one far above the starting loss stops the run with a clear
message instead of writing broken depth. Each epoch is checkpointed and a rerun
with the same inputs continues from the last checkpoint.

The modules: ``config`` (the settings), ``clip`` (the clip as tensors, pair batches),
``targets`` (the warm start's targets, the camera check), ``objective`` (the losses),
``trainer`` (warm start, epochs, guards, checkpoints), ``postprocess`` (upsampling, edge
picking, view fusion) and ``stage`` (the entry :func:`run`).
"""

from .config import FinetuneConfig
from .stage import FinetuneResult, run

__all__ = ["FinetuneConfig", "FinetuneResult", "run"]
