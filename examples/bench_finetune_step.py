"""One fine-tuning step: its working set (model, gradients, optimiser state, activations) and its time.

    python examples/bench_finetune_step.py                     # default preset (0.34 of the depth resolution)
    python examples/bench_finetune_step.py --resolution 1.0 --precision fp32 --refine-channels 0   # paper preset
    python examples/bench_finetune_step.py --pairs 1           # about a warm-start step of 2 frames

Model, gradient and Adam-state sizes are counted from the tensors; the activations of one
optimiser step (``--pairs`` pairs of 384x216 depth frames at ``--resolution``, both directions,
their frames sharing one forward pass) are measured as the rise of peak resident memory over
the same process before the step. The step time is the median of ``--steps`` timed steps after
three untimed ones.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from cvd.device import PRECISIONS, autocast_dtype
from cvd.finetune.objective import network_depth
from cvd.losses import geometric_pair_losses
from cvd.prior import load_prior


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=float, default=0.34)
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20, help="timed steps (default: 20)")
    ap.add_argument("--precision", choices=PRECISIONS, default="auto", help="as finetune.precision (default: auto)")
    ap.add_argument("--refine-channels", type=int, default=16,
                    help="as finetune.refine_channels: width of the edge refiner, 0 = none (default: 16)")
    args = ap.parse_args()
    if args.refine_channels < 0:
        ap.error("--refine-channels must be >= 0")
    dtype = autocast_dtype(args.precision, torch.device("cpu"))
    torch.set_num_threads(args.threads)
    W, H = round(384 * args.resolution), round(216 * args.resolution)
    frames = min(2 * args.pairs, args.pairs + 3)  # hierarchical pairs share frames: about 7 for 4 pairs
    model, _ = load_prior(None)
    if args.refine_channels:
        model.add_refiner(args.refine_channels)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)
    images = torch.rand(frames, 3, H, W)
    K = torch.tensor([[W * 0.8, 0, W / 2], [0, W * 0.8, H / 2], [0, 0, 1]]).expand(2 * args.pairs, 3, 3)
    T = torch.eye(4).expand(2 * args.pairs, 4, 4).clone()
    T[:, 0, 3] = 0.05
    flow = torch.zeros(2 * args.pairs, H, W, 2)
    mask = torch.ones(2 * args.pairs, H, W, dtype=torch.bool)
    src = torch.arange(2 * args.pairs) % frames
    dst = (src + 1) % frames

    def step() -> float:
        t0 = time.perf_counter()
        depth = network_depth(model, images, 1.0, dtype)
        s, d, _ = geometric_pair_losses(depth[src], depth[dst], flow, mask, K, K, T, 2.0)
        opt.zero_grad()
        (s + 0.1 * d).mean().backward()
        opt.step()
        return time.perf_counter() - t0

    base = peak_mb()
    for _ in range(3):  # the first steps allocate Adam's state and the allocator's pools
        step()
    step_mb = peak_mb() - base
    seconds = statistics.median(step() for _ in range(max(1, args.steps)))
    n = sum(p.numel() for p in model.parameters())
    model_mb = n * 4 / 2**20
    adam_mb = sum(v.numel() * v.element_size() for st in opt.state.values() for v in st.values() if torch.is_tensor(v)) / 2**20
    print(f"working size {W}x{H}, {args.pairs} pairs ({frames} frames in one forward pass), "
          f"{'float32' if dtype is None else 'bfloat16 autocast'}, "
          f"{f'edge refiner of {args.refine_channels} channels' if args.refine_channels else 'no edge refiner'}")
    print(f"model {model_mb:.1f} MB, gradients {model_mb:.1f} MB, Adam state {adam_mb:.1f} MB ({n:,} parameters)")
    print(f"one optimiser step raises peak resident memory by {step_mb:.0f} MB (activations, gradients, Adam state, "
          f"allocator pools) over {base:.0f} MB before it")
    print(f"one step takes {seconds:.3f} s (median of {max(1, args.steps)}, {args.threads} threads)")


if __name__ == "__main__":
    main()
