"""Depth, multi-view consistency and pose metrics, and ``cvd eval``.

Depth is aligned with **one scale per sequence** (median ratio over all valid
pixels of all frames); per-frame alignment is reported only as a secondary
figure because it hides flicker.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from . import geometry
from .errors import CvdError
from .finetune.windows import window_owners
from .result import ResultFolder

CONSISTENCY_GAPS = (1, 4, 16)
VISIBILITY_TOL = 0.02


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Standard errors over 1-D arrays of already aligned, valid depths."""
    ratio = np.maximum(pred / gt, gt / pred)
    diff = pred - gt
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(pred) - np.log(gt)) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
    }


def _valid(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.isfinite(pred) & np.isfinite(gt) & (pred > 0) & (gt > 0)


def median_scale(preds: list[np.ndarray], gts: list[np.ndarray]) -> float:
    """Median of gt / pred over the valid pixels of all given frames."""
    ratios = np.concatenate([(g / p)[_valid(p, g)] for p, g in zip(preds, gts)])
    if ratios.size == 0:
        raise CvdError("no pixel is valid in both prediction and ground truth", hint="check that the depth maps are not all zero")
    return float(np.median(ratios))


def pooled_depths(preds: list[np.ndarray], gts: list[np.ndarray], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """1-D arrays of the scaled prediction and the ground truth over the valid pixels of all frames."""
    p_all = np.concatenate([(p * scale)[_valid(p, g)] for p, g in zip(preds, gts)])
    g_all = np.concatenate([g[_valid(p, g)] for p, g in zip(preds, gts)])
    return p_all, g_all


def depth_metrics(preds: list[np.ndarray], gts: list[np.ndarray]) -> dict:
    """Errors after one scale per sequence (also per ground-truth depth band, :func:`depth_bands`),
    plus AbsRel/delta1 after per-frame scales and each frame's AbsRel under the sequence scale
    (where flicker shows)."""
    scale = median_scale(preds, gts)
    p_all, g_all = pooled_depths(preds, gts, scale)
    seq = depth_errors(p_all, g_all)
    pf_p, pf_g = [], []
    for p, g in zip(preds, gts):
        m = _valid(p, g)
        if m.any():
            pf_p.append(p[m] * np.median(g[m] / p[m]))
            pf_g.append(g[m])
    pf = depth_errors(np.concatenate(pf_p), np.concatenate(pf_g))
    coverage = float(np.mean(np.concatenate([_valid(p, g)[g > 0] for p, g in zip(preds, gts)])))
    by_frame = [float(np.mean(np.abs(p[m] * scale - g[m]) / g[m])) if m.any() else float("nan")
                for p, g in zip(preds, gts) for m in [_valid(p, g)]]
    return {"scale": scale, "sequence": seq, "per_frame": {k: pf[k] for k in ("abs_rel", "delta1")},
            "coverage": coverage, "abs_rel_by_frame": by_frame, "by_depth": depth_bands(p_all, g_all)}


def depth_bands(p_all: np.ndarray, g_all: np.ndarray, first: float = 2.0, bands: int = 9) -> list[dict]:
    """Where the error lies by distance: already aligned, valid depths (1-D, as
    :func:`pooled_depths` gives them) binned by ground-truth depth, in bands ``[0, first)``,
    doubling from there, the last one open-ended.

    Per non-empty band: its edges ``lo``/``hi`` (metres, ``hi`` None for the last), ``share`` of
    the pixels, ``outside`` (share of *all* pixels that lie in the band outside 1.25x: what
    delta1 misses there), ``abs_rel``, ``abs_rel_part`` (the band's part of the whole AbsRel)
    and ``median_ratio`` of scaled prediction to truth (below 1: too near)."""
    rel = np.abs(p_all - g_all) / g_all
    outside = np.maximum(p_all / g_all, g_all / p_all) >= 1.25
    edges = [0.0] + [first * 2.0**k for k in range(bands - 1)] + [np.inf]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        band = (g_all >= lo) & (g_all < hi)
        if band.any():
            rows.append({"lo": lo, "hi": float(hi) if np.isfinite(hi) else None, "share": float(band.mean()),
                         "outside": float(np.mean(outside & band)), "abs_rel": float(rel[band].mean()),
                         "abs_rel_part": float(rel[band].sum() / len(g_all)),
                         "median_ratio": float(np.median(p_all[band] / g_all[band]))})
    return rows


def pair_consistency(D_i: torch.Tensor, D_j: torch.Tensor, G_i: torch.Tensor, G_j: torch.Tensor,
                     K_i: torch.Tensor, K_j: torch.Tensor, j_from_i: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel consistency error of (already scaled) predictions D for pairs (i, j).

    Unproject D_i, move into j, project; where ground truth G says the point is visible in j,
    the error is |z_i->j - D_j(p)| / D_j(p), D_j sampled bilinearly.

    Args:
        D_i, D_j, G_i, G_j: (B, H, W); K_i, K_j: (B, 3, 3); j_from_i: (B, 4, 4).
    Returns:
        error (B, H, W) and the (B, H, W) mask of the pixels it counts on.
    """
    H, W = D_i.shape[-2:]
    _, _, visible = geometry.rigid_flow(G_i, G_j, K_i, K_j, j_from_i, VISIBILITY_TOL)
    uv, z = geometry.reproject(D_i, K_i, K_j, j_from_i)
    d_at = geometry.sample(D_j[:, None], uv)[:, 0]
    ok_j = geometry.sample((D_j > 0).to(D_j.dtype)[:, None], uv)[:, 0] > 0.999
    mask = visible & (D_i > 0) & geometry.in_image(uv, H, W) & ok_j & (d_at > 0)
    return (z - d_at).abs() / d_at.clamp_min(1e-12), mask


def consistency_error(
    preds: list[np.ndarray],
    gts: list[np.ndarray],
    K: np.ndarray,
    cam_from_world: np.ndarray,
    gaps=CONSISTENCY_GAPS,
    chunk: int = 8,
    sources: np.ndarray | None = None,
) -> dict:
    """Multi-view consistency of (already scaled) predicted depth.

    :func:`pair_consistency` over the pairs (i, i+g) for each gap g, with the reference cameras.

    Args:
        preds, gts: N arrays (H, W); K: (N, 3, 3); cam_from_world: (N, 4, 4); sources: (N,) bool,
        only the pairs whose frame i it marks count (None: all).
    Returns:
        {"mean": over all pixels of all pairs, "per_gap": {g: mean}, "pixels": count}
    """
    per_gap, total, count = {}, 0.0, 0
    D = torch.from_numpy(np.stack(preds).astype(np.float64))
    G = torch.from_numpy(np.stack(gts).astype(np.float64))
    Kt = torch.from_numpy(np.asarray(K, np.float64))
    Pt = torch.from_numpy(np.asarray(cam_from_world, np.float64))
    for g in gaps:
        s_sum, s_cnt = 0.0, 0
        for start in range(0, max(len(preds) - g, 0), chunk):
            i = torch.arange(start, min(start + chunk, len(preds) - g))
            if sources is not None:
                i = i[torch.from_numpy(np.asarray(sources, bool))[i]]
                if len(i) == 0:
                    continue
            j = i + g
            err, m = pair_consistency(D[i], D[j], G[i], G[j], Kt[i], Kt[j], geometry.relative_pose(Pt[i], Pt[j]))
            err = err[m]
            s_sum += float(err.sum())
            s_cnt += int(m.sum())
        if len(preds) > g:
            per_gap[g] = s_sum / s_cnt if s_cnt else float("nan")
        total += s_sum
        count += s_cnt
    return {"mean": total / count if count else float("nan"), "per_gap": per_gap, "pixels": count}


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 3) camera centres of (N, 4, 4) poses."""
    R, t = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ||dst - (s R src + t)|| for (N, 3) points."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def _angle_deg(R: np.ndarray) -> np.ndarray:
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def pose_metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Relative-rotation error over all frame pairs and ATE after Sim(3) alignment.

    ATE is the RMSE of camera centres, also given in % of the trajectory extent
    (diagonal of the bounding box of the ground-truth centres).
    """
    Rp, Rg = pred[:, :3, :3], gt[:, :3, :3]
    i, j = np.triu_indices(len(pred), k=1)
    rel_p = Rp[j] @ Rp[i].transpose(0, 2, 1)
    rel_g = Rg[j] @ Rg[i].transpose(0, 2, 1)
    rot = _angle_deg(rel_p @ rel_g.transpose(0, 2, 1))
    cp, cg = camera_centres(pred), camera_centres(gt)
    s, R, t = umeyama(cp, cg)
    residual = np.linalg.norm(cg - (s * cp @ R.T + t), axis=1)
    extent = float(np.linalg.norm(cg.max(0) - cg.min(0)))
    ate = float(np.sqrt(np.mean(residual**2)))
    return {
        "rotation_error_deg_mean": float(rot.mean()) if rot.size else 0.0,
        "rotation_error_deg_median": float(np.median(rot)) if rot.size else 0.0,
        "ate": ate,
        "ate_percent": 100.0 * ate / extent if extent > 0 else 0.0,
        "trajectory_extent": extent,
    }


@dataclass
class _Matched:
    pred_depth: list
    gt_depth: list
    K: np.ndarray  # reference intrinsics on the prediction's grid
    gt_poses: np.ndarray
    pred_poses: np.ndarray
    registered: np.ndarray
    keyframe: np.ndarray


def _gt_on_grid(depth: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth resized to a prediction grid that covers the same field of view."""
    H, W = depth.shape
    if (W, H) == (width, height):
        return depth, K
    return (cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST_EXACT),
            geometry.rescale_intrinsics(K, (W, H), (width, height)))


def match_frames(pred: ResultFolder, gt: ResultFolder, depth: np.ndarray | None = None) -> _Matched:
    """The prediction's frames next to the ground-truth frames of the same ``source_index``: depths
    on the prediction's grid (``depth`` in place of the result's own, when given), intrinsics and poses."""
    pc, gc = pred.read_cameras(), gt.read_cameras()
    if depth is not None and depth.shape != (len(pc.frames), pc.height, pc.width):
        raise CvdError(f"depth has shape {depth.shape}, cameras.json says {len(pc.frames)}x{pc.height}x{pc.width}")
    if abs(pc.width / pc.height - gc.width / gc.height) > 0.01 * gc.width / gc.height:
        raise CvdError(
            f"aspect ratios differ: prediction {pc.width}x{pc.height}, ground truth {gc.width}x{gc.height}",
            hint="evaluate results whose frames cover the same field of view",
        )
    by_index = {f.source_index: f for f in gc.frames}
    given = {f.name: d for f, d in zip(pc.frames, depth)} if depth is not None else {}
    pairs = [(pf, by_index[pf.source_index]) for pf in pc.frames if pf.source_index in by_index]
    if len(pairs) < 2:
        raise CvdError("fewer than 2 frames of the prediction match ground-truth frames by source_index",
                       hint="compare results made from the same clip")
    pd, gd, Ks = [], [], []
    for pf, gf in pairs:
        p = given[pf.name] if given else pred.read_depth(pf.name)
        if p.shape != (pc.height, pc.width):
            raise CvdError(f"depth {pf.name} has shape {p.shape}, cameras.json says {pc.height}x{pc.width}")
        g, K = _gt_on_grid(gt.read_depth(gf.name), gf.K, pc.width, pc.height)
        pd.append(p)
        gd.append(g)
        Ks.append(K)
    return _Matched(pd, gd, np.stack(Ks), np.stack([g.cam_from_world for _, g in pairs]),
                    np.stack([p.cam_from_world for p, _ in pairs]), np.array([p.registered for p, _ in pairs]),
                    np.array([p.keyframe for p, _ in pairs]))


def evaluate(pred_dir, gt_dir, depth: np.ndarray | None = None, gaps=CONSISTENCY_GAPS) -> dict:
    """All metrics of a result folder against a ground-truth folder; ``depth`` (N, H, W), in the
    order of the result's cameras, is scored in place of the result's own depth maps; ``gaps``:
    the frame gaps of the consistency error."""
    pred, gt = ResultFolder(pred_dir).require(), ResultFolder(gt_dir).require()
    m = match_frames(pred, gt, depth)
    errors = depth_metrics(m.pred_depth, m.gt_depth)
    scaled = [p * errors["scale"] for p in m.pred_depth]
    consistency = consistency_error(scaled, m.gt_depth, m.K, m.gt_poses, gaps)
    n_gt = len(gt.read_cameras().frames)
    poses = {"registered_fraction": float(m.registered.sum()) / n_gt}
    if m.registered.sum() >= 3:
        poses.update(pose_metrics(m.pred_poses[m.registered], m.gt_poses[m.registered]))
    out = {"frames": len(m.pred_depth), "depth": errors, "consistency": consistency, "poses": poses}
    if not m.keyframe.all():
        out["by_kind"] = {kind: _kind_metrics(m, scaled, errors["scale"], chosen, gaps)
                          for kind, chosen in (("keyframes", m.keyframe), ("inbetween", ~m.keyframe))}
    windows = _finetune_windows(pred)
    if len(windows) > 1:
        out["window_seams"] = window_seams(scaled, m, windows, gaps)
    return out


def _finetune_windows(result: ResultFolder) -> list[range]:
    """The windows of keyframes the result was fine-tuned in, from its report (one, or none without a report)."""
    finetune = (result.read_report() or {}).get("stages", {}).get("finetune") or {}
    return [range(*w["frames"]) for w in finetune.get("windows", [])]


def window_seams(scaled: list[np.ndarray], m: _Matched, windows: list[range], gaps=CONSISTENCY_GAPS) -> dict:
    """Consistency error of the pairs (i, i + g) whose two frames take their depth from the same window's
    network ("inside") and of those across a border between windows ("across"), per gap and as the mean
    over the gaps that have both (the error grows with the gap, and pairs across a border are more often
    far apart); a frame between keyframes counts with the keyframe before it
    (:func:`cvd.finetune.windows.window_owners`)."""
    n = len(scaled)
    key_positions = np.nonzero(m.keyframe)[0]
    before = np.clip(np.searchsorted(key_positions, np.arange(n), side="right") - 1, 0, None)
    owner = window_owners(windows, len(key_positions))[before]
    per_gap = {}
    for g in (g for g in gaps if g < n):
        row = {}
        for name, same in (("inside", True), ("across", False)):
            sources = np.zeros(n, bool)
            sources[:n - g] = (owner[:n - g] == owner[g:]) == same
            c = consistency_error(scaled, m.gt_depth, m.K, m.gt_poses, (g,), sources=sources)
            row.update({name: c["mean"] if c["pixels"] else float("nan"), f"{name}_pixels": c["pixels"]})
        per_gap[g] = row
    both = [r for r in per_gap.values() if r["inside_pixels"] and r["across_pixels"]]
    mean = lambda name: float(np.mean([r[name] for r in both])) if both else float("nan")
    return {"inside": mean("inside"), "across": mean("across"), "per_gap": per_gap,
            "inside_pixels": sum(r["inside_pixels"] for r in per_gap.values()),
            "across_pixels": sum(r["across_pixels"] for r in per_gap.values())}


def _kind_metrics(m: _Matched, scaled: list[np.ndarray], scale: float, chosen: np.ndarray, gaps) -> dict:
    """AbsRel and delta1 (under the sequence's scale) and the consistency error of the pairs that
    start at the ``chosen`` frames, for keyframes and frames between keyframes apart."""
    picked = np.nonzero(chosen)[0]
    p_all, g_all = pooled_depths([m.pred_depth[k] for k in picked], [m.gt_depth[k] for k in picked], scale)
    errors = depth_errors(p_all, g_all)
    consistency = consistency_error(scaled, m.gt_depth, m.K, m.gt_poses, gaps, sources=chosen)
    return {"frames": int(len(picked)), "abs_rel": errors["abs_rel"], "delta1": errors["delta1"],
            "consistency": consistency["mean"]}


def format_table(metrics: dict, by_depth: bool = False) -> str:
    """A short human-readable table of :func:`evaluate`'s output; ``by_depth`` adds the error per
    ground-truth depth band (:func:`depth_bands`)."""
    d, c, p = metrics["depth"], metrics["consistency"], metrics["poses"]
    s = d["sequence"]
    lines = [
        f"frames evaluated        {metrics['frames']}",
        f"depth coverage          {d['coverage']:.3f}",
        f"sequence scale          {d['scale']:.4g}",
        "depth (one scale per sequence)",
        "  " + "  ".join(f"{k:>8s}" for k in s),
        "  " + "  ".join(f"{v:8.4f}" for v in s.values()),
        f"depth (per-frame scale) abs_rel {d['per_frame']['abs_rel']:.4f}  delta1 {d['per_frame']['delta1']:.4f}",
        "consistency error       " + f"{c['mean']:.4f}  ("
        + ", ".join(f"gap {g}: {v:.4f}" for g, v in c["per_gap"].items()) + ")",
        f"registered frames       {p['registered_fraction']:.3f}",
    ]
    for kind, k in metrics.get("by_kind", {}).items():
        lines.append(f"{kind:<23s} {k['frames']} frames: abs_rel {k['abs_rel']:.4f}  delta1 {k['delta1']:.4f}  "
                     f"consistency {k['consistency']:.4f}")
    if "window_seams" in metrics:
        w = metrics["window_seams"]
        lines.append(f"consistency by window   inside {w['inside']:.4f}  across borders {w['across']:.4f}")
    if "ate" in p:
        lines.append(f"rotation error (deg)    mean {p['rotation_error_deg_mean']:.3f}  median {p['rotation_error_deg_median']:.3f}")
        lines.append(f"ATE                     {p['ate']:.4g}  ({p['ate_percent']:.3f} % of extent)")
    if by_depth:
        lines.append("by ground-truth depth   pixels  outside 1.25x  abs_rel  of abs_rel  median ratio")
        for b in d["by_depth"]:
            name = f"{b['lo']:g}-{b['hi']:g} m" if b["hi"] is not None else f">= {b['lo']:g} m"
            lines.append(f"  {name:<20s} {b['share']:7.1%} {b['outside']:14.1%} {b['abs_rel']:8.3f} "
                         f"{b['abs_rel_part']:11.4f} {b['median_ratio']:13.3f}")
    return "\n".join(lines)


def flows_with_truth(flow_dir, pred_dir, gt_dir, at_infinity: bool = False):
    """For every stored pair and direction (a, b): the gap, frame a's ground-truth frame and depth,
    the flow and its validity mask, the flow that ground-truth depth and poses give and where that
    is visible in b (:func:`cvd.geometry.rigid_flow`), on the flow's grid; with ``at_infinity``
    also the flow of points at infinity (the rotation's part alone)."""
    from .flow import FlowStore

    store = FlowStore(Path(flow_dir))
    pc = ResultFolder(pred_dir).read_cameras()
    gt = ResultFolder(gt_dir)
    by_index = {f.source_index: f for f in gt.read_cameras().frames}
    W, H = pc.width, pc.height
    t = lambda x: torch.from_numpy(np.asarray(x, np.float64))[None]
    for i, j in store.pairs:
        pf = store.load(i, j)
        for a, b, flow, mask in ((i, j, pf.flow_ij, pf.mask_ij), (j, i, pf.flow_ji, pf.mask_ji)):
            ga, gb = by_index[pc.frames[a].source_index], by_index[pc.frames[b].source_index]
            da, Ka = _gt_on_grid(gt.read_depth(ga.name), ga.K, W, H)
            db, Kb = _gt_on_grid(gt.read_depth(gb.name), gb.K, W, H)
            T = geometry.relative_pose(t(ga.cam_from_world), t(gb.cam_from_world))
            gflow, _, vis = geometry.rigid_flow(t(da), t(db), t(Ka), t(Kb), T)
            pair = {"gap": j - i, "gt_frame": ga, "depth": da, "flow": flow, "mask": mask,
                    "true_flow": gflow[0].numpy(), "visible": vis[0].numpy()}
            if at_infinity:
                far = geometry.rigid_flow(t(np.full_like(da, 1e9)), t(db), t(Ka), t(Kb), T)[0]
                pair["flow_at_infinity"] = far[0].numpy()
            yield pair


def flow_metrics(flow_dir, pred_dir, gt_dir, moving_masks: bool = False) -> dict:
    """Flow accuracy against the flow implied by ground-truth depth and poses.

    For every stored pair and direction: end-point error on the pixels the
    validity mask keeps, and the fraction of non-occluded pixels it keeps.
    With ``moving_masks``, also the fraction of moving-object pixels (from the
    ground truth's ``masks/``) that the validity mask removes. Grouped by gap.
    """
    gt = ResultFolder(gt_dir)
    stats: dict[int, dict] = {}
    for pair in flows_with_truth(flow_dir, pred_dir, gt_dir):
        flow, mask, gflow, vis = pair["flow"], pair["mask"], pair["true_flow"], pair["visible"]
        s = stats.setdefault(pair["gap"], {"epe": [], "visible": 0, "kept_visible": 0, "moving": 0, "moving_removed": 0})
        if moving_masks:
            m = cv2.imread(str(gt.root / "masks" / f"{pair['gt_frame'].name}.png"), cv2.IMREAD_GRAYSCALE)
            moving = cv2.resize(m, vis.shape[::-1], interpolation=cv2.INTER_NEAREST) < 128
            s["moving"] += int(moving.sum())
            s["moving_removed"] += int((moving & ~mask).sum())
            vis = vis & ~moving
        keep = mask & vis
        s["epe"].append(np.linalg.norm(flow - gflow, axis=-1)[keep])
        s["visible"] += int(vis.sum())
        s["kept_visible"] += int(keep.sum())
    out = {}
    for gap, s in sorted(stats.items()):
        e = np.concatenate(s["epe"]) if s["epe"] else np.zeros(0)
        out[gap] = {
            "median_epe": float(np.median(e)) if e.size else float("nan"),
            "under_3px": float((e < 3).mean()) if e.size else float("nan"),
            "keep_rate": s["kept_visible"] / max(s["visible"], 1),
            "moving_removed": s["moving_removed"] / s["moving"] if s["moving"] else None,
            "moving_pixels": s["moving"],
        }
    return out
