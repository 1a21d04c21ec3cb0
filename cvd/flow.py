"""Stage 4: dense optical flow for every pair, both ways, with validity masks.

Flow is computed at depth resolution on the undistorted frames. A flow vector
is kept when it (1) lands inside the image, (2) passes the forward-backward
check |f_ij(x) + f_ji(x + f_ij(x))| < fb_abs_px + fb_rel * |f_ij(x)|, (3) lies
within ``epipolar_px`` of its epipolar line under the SfM poses (drops moving
objects and mismatches whose motion leaves the line) -- and its pixel does not
leave the line in any other pair of its frame --, and (4) is not in a user mask.
Where DIS fails the check over a large region of two adjacent frames, DeepFlow's
vectors fill it in (``fallback``). Stored as ``work/flow/IIIIII_JJJJJJ.npz``
(float16 flow, bit-packed masks), loaded lazily per pair.
"""

from __future__ import annotations

import copy
import logging
import threading
from concurrent.futures import CancelledError, ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from .cache import Stage
from .device import cpu_threads
from .errors import CvdError, check_settings
from .progress import progress_bar
from .result import read_json, write_json_atomic
from .sfm import Reconstruction

log = logging.getLogger(__name__)

METHODS = ("dis", "deepflow", "farneback")
FALLBACKS = ("none", "deepflow")
FALLBACK_SCALE = 0.5  # DeepFlow's resolution in the fallback, relative to the flow's
FALLBACK_FB_PX = 0.5  # its forward-backward bound (no relative term: its wrong vectors are large and self-consistent)
FALLBACK_MAX_GAP = 1  # adjacent frames: at gap 2+ DeepFlow's vectors on orbit's wall were wrong yet consistent
DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


@dataclass
class FlowConfig:
    """Optical flow of every pair and the checks that drop its wrong vectors; pixel thresholds are at
    depth resolution."""

    method: str = "dis"
    """"dis", "deepflow" (cv2.optflow, slower, better at large motion) or "farneback"."""
    dis_preset: str = "medium"
    """DIS preset: ultrafast | fast | medium."""
    fallback: str = "deepflow"
    """"deepflow" or "none": where the main method's flow of two adjacent frames fails the
    forward-backward check over a connected region of at least ``fallback_min_area`` of the frame (a near
    object with repetitive texture, not a thin occlusion strip), DeepFlow is run on the pair at half
    resolution and its vectors replace the failed ones where they pass a stricter check themselves (off
    when method is "deepflow" already)."""
    fallback_min_area: float = 0.01
    """Smallest failed region, as a share of the frame, that calls the fallback."""
    fb_abs_px: float = 1.0
    """Forward-backward check: a vector is kept where its round trip ends within
    ``fb_abs_px + fb_rel x |flow|`` pixels."""
    fb_rel: float = 0.05
    """Share of the flow's length added to ``fb_abs_px`` in the forward-backward check."""
    epipolar_px: float = 2.0
    """Flow farther than this from its epipolar line, in pixels, is dropped."""
    use_masks: bool = True
    """Also drop pixels that the user's masks (``--mask-dir``) mark as moving."""
    moving_per_frame: bool = True
    """A pixel whose flow passes the forward-backward check but leaves its epipolar line in any pair of its
    frame is treated as moving in every pair of that frame (slow objects stay within the threshold over
    one frame but not over several)."""
    photometric_max: float = 8.0
    """A vector is also dropped where the 5x5 mean grey-level difference (0-255) between its pixel and where
    it lands reaches this or ``photometric_rel`` times that difference's median over the pair direction's
    vectors that pass the forward-backward check, whichever is larger (:func:`photometric_mask`; at a depth
    edge the flow of the nearer surface spills onto the farther one, agrees with itself both ways and
    lands on other texture; 0: off)."""
    photometric_rel: float = 2.0
    """Multiple of the median grey-level difference in the photometric check (see ``photometric_max``)."""
    match_exposure: bool = True
    """Scale the second frame's grey levels to the first's mean before the flow (:func:`match_exposure`;
    auto exposure changes the gain between frames, which brightness constancy reads as motion)."""

    def validate(self) -> None:
        """Raise CvdError for settings no clip can satisfy (before any stage runs)."""
        if self.method not in METHODS:
            raise CvdError(f"unknown flow method {self.method!r}", hint=f"choose one of {', '.join(METHODS)}")
        if self.dis_preset not in DIS_PRESETS:
            raise CvdError(f"unknown DIS preset {self.dis_preset!r}", hint=f"choose one of {', '.join(DIS_PRESETS)}")
        if self.fallback not in FALLBACKS:
            raise CvdError(f"unknown flow fallback {self.fallback!r}", hint=f"choose one of {', '.join(FALLBACKS)}")
        check_settings("flow", [("fb_abs_px", self.fb_abs_px, self.fb_abs_px > 0, "> 0"),
                                ("fb_rel", self.fb_rel, self.fb_rel >= 0, ">= 0"),
                                ("epipolar_px", self.epipolar_px, self.epipolar_px > 0, "> 0"),
                                ("photometric_max", self.photometric_max, self.photometric_max >= 0, ">= 0"),
                                ("photometric_rel", self.photometric_rel, self.photometric_rel >= 0, ">= 0"),
                                ("fallback_min_area", self.fallback_min_area, 0 < self.fallback_min_area <= 1,
                                 "in (0, 1]")])


@dataclass
class PairFlow:
    """Flow of one pair: (H, W, 2) float32 fields and (H, W) bool masks."""

    i: int
    j: int
    flow_ij: np.ndarray
    mask_ij: np.ndarray
    flow_ji: np.ndarray
    mask_ji: np.ndarray


def flow_estimator(cfg: FlowConfig):
    """A function (grey_a, grey_b) -> (H, W, 2) flow a -> b of the configured method."""
    if cfg.method == "dis":
        dis = cv2.DISOpticalFlow_create(DIS_PRESETS[cfg.dis_preset])
        return lambda a, b: dis.calc(a, b, None)
    if cfg.method == "deepflow":
        deep = cv2.optflow.createOptFlow_DeepFlow()
        return lambda a, b: deep.calc(a, b, None)
    return lambda a, b: cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 5, 15, 5, 7, 1.5, 0)


@lru_cache(maxsize=4)
def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinate grids (read-only, shared between calls)."""
    return np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))


def _landing(f_ij: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each pixel's vector lands (x, y) and whether that is inside the image, all (H, W)."""
    h, w = f_ij.shape[:2]
    gx, gy = _grid(h, w)
    x, y = gx + f_ij[..., 0], gy + f_ij[..., 1]
    return x, y, (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)


@lru_cache(maxsize=4)
def _grid64(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_grid` in float64, for the epipolar distance."""
    return tuple(g.astype(np.float64) for g in _grid(h, w))


def forward_backward_mask(f_ij: np.ndarray, f_ji: np.ndarray, abs_px: float, rel: float) -> np.ndarray:
    """(H, W) mask of vectors that land inside the image and agree with the reverse flow."""
    x, y, inside = _landing(f_ij)
    back = cv2.remap(f_ji, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    err = np.linalg.norm(f_ij + back, axis=-1)
    return inside & (err < abs_px + rel * np.linalg.norm(f_ij, axis=-1))


def failed_regions(f_ij: np.ndarray, f_ji: np.ndarray, cfg: FlowConfig) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) masks, in frame i and frame j, of connected regions of at least
    ``cfg.fallback_min_area`` of the frame whose flow lands inside the image but
    fails the forward-backward check (after a 5x5 opening that removes thin strips)."""
    out = []
    h, w = f_ij.shape[:2]
    kernel = np.ones((5, 5), np.uint8)
    for f_ab, f_ba in ((f_ij, f_ji), (f_ji, f_ij)):
        failed = _landing(f_ab)[2] & ~forward_backward_mask(f_ab, f_ba, cfg.fb_abs_px, cfg.fb_rel)
        failed = cv2.morphologyEx(failed.astype(np.uint8), cv2.MORPH_OPEN, kernel)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(failed, connectivity=8)
        big = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= cfg.fallback_min_area * h * w]
        out.append(np.isin(labels, big))
    return out[0], out[1]


def match_exposure(img_ref: np.ndarray, img: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey ``img`` times the gain that gives it ``img_ref``'s mean grey level,
    clipped to 0-255 (a frame's exposure change is one gain; see docs/notes/2026-12-22-flow-exposure.md)."""
    gain = float(img_ref.mean()) / max(float(img.mean()), 1.0)
    return np.clip(img.astype(np.float32) * gain + 0.5, 0, 255).astype(np.uint8)


def flow_both_ways(estimate, grey_a: np.ndarray, grey_b: np.ndarray, cfg: FlowConfig) -> tuple[np.ndarray, np.ndarray]:
    """Flow a -> b and b -> a (H, W, 2) of ``estimate`` (:func:`flow_estimator`), b's exposure matched to
    a's first where ``cfg.match_exposure``."""
    if cfg.match_exposure:
        grey_b = match_exposure(grey_a, grey_b)
    return estimate(grey_a, grey_b), estimate(grey_b, grey_a)


def photometric_error(img_i: np.ndarray, img_j: np.ndarray, f_ij: np.ndarray) -> np.ndarray:
    """(H, W) mean absolute grey-level difference over 5x5 pixels between frame i
    and frame j warped back along f_ij (uint8 frames, 0-255 scale)."""
    x, y, _ = _landing(f_ij)
    warped = cv2.remap(img_j.astype(np.float32), x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.blur(np.abs(img_i.astype(np.float32) - warped), (5, 5))


def photometric_mask(img_i: np.ndarray, img_j: np.ndarray, f_ij: np.ndarray, valid: np.ndarray,
                     max_error: float, rel: float) -> np.ndarray:
    """(H, W) mask of vectors whose :func:`photometric_error` is below ``max_error``, or below
    ``rel`` times its median over the ``valid`` vectors where that is larger (noise and exposure
    changes raise the whole frame's error, not one region's)."""
    error = photometric_error(img_i, img_j, f_ij)
    limit = max(max_error, rel * float(np.median(error[valid]))) if valid.any() else max_error
    return error < limit


def repair_flow(img_i, img_j, f_ij, f_ji, cfg: FlowConfig, deepflow):
    """Replace the main method's vectors in its large failed regions by DeepFlow's
    where DeepFlow's pass the forward-backward check (bound ``FALLBACK_FB_PX``) and
    match the frames better (:func:`photometric_error`). DeepFlow runs on the whole
    frames at ``FALLBACK_SCALE`` of the resolution (on a window around the regions
    it loses the context it needs). Returns both fields and the (H, W) masks of the
    replaced vectors in frame i and frame j."""
    fail_i, fail_j = failed_regions(f_ij, f_ji, cfg)
    if not (fail_i.any() or fail_j.any()):
        return f_ij, f_ji, fail_i, fail_j
    h, w = fail_i.shape
    small = (round(w * FALLBACK_SCALE), round(h * FALLBACK_SCALE))
    a, b = (cv2.resize(img, small, interpolation=cv2.INTER_AREA) for img in (img_i, img_j))
    up = lambda f: cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR) * np.float32([w / small[0], h / small[1]])
    d_ij, d_ji = up(deepflow(a, b)), up(deepflow(b, a))
    f_ij, f_ji = f_ij.copy(), f_ji.copy()
    replaced = []
    for f, d_ab, d_ba, fail, img_a, img_b in ((f_ij, d_ij, d_ji, fail_i, img_i, img_j),
                                              (f_ji, d_ji, d_ij, fail_j, img_j, img_i)):
        use = fail & forward_backward_mask(d_ab, d_ba, FALLBACK_FB_PX, 0.0)
        use &= photometric_error(img_a, img_b, d_ab) < photometric_error(img_a, img_b, f)
        f[use] = d_ab[use]
        replaced.append(use)
    return f_ij, f_ji, replaced[0], replaced[1]


def epipolar_distance(f_ij: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, j_from_i: np.ndarray) -> np.ndarray | None:
    """(H, W) distance in pixels of x + f_ij(x) from the epipolar line of x in
    image j, or None when the baseline is too short for the check to mean anything."""
    R, t = j_from_i[:3, :3], j_from_i[:3, 3]
    if np.linalg.norm(t) < 1e-3:  # poses are in units of the median scene depth
        return None
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K_j).T @ tx @ R @ np.linalg.inv(K_i)
    gx, gy = _grid64(*f_ij.shape[:2])
    a, b, c = (F[k, 0] * gx + F[k, 1] * gy + F[k, 2] for k in range(3))  # the line of each pixel
    d = np.abs(a * (gx + f_ij[..., 0]) + b * (gy + f_ij[..., 1]) + c) / np.maximum(np.hypot(a, b), 1e-12)
    return d.astype(np.float32)


def _pair_path(root: Path, i: int, j: int) -> Path:
    return root / f"{i:06d}_{j:06d}.npz"


class FlowStore:
    """Lazy access to the stored flow of every pair."""

    def __init__(self, root: Path):
        self.root = Path(root)
        index = read_json(self.root / "index.json", "flow index")
        self.pairs = [tuple(p) for p in index["pairs"]]
        self.valid_fraction = {tuple(p): tuple(v) for p, v in zip(index["pairs"], index["valid_fraction"])}
        self.epipolar_agreement = [tuple(a) for a in index.get("epipolar_agreement", [(None, None)] * len(self.pairs))]
        self.first = 0  # frame index 0 of this store is frame ``first`` of the stored clip

    def load(self, i: int, j: int) -> PairFlow:
        return _load_pair(self.root, i + self.first, j + self.first)

    def window(self, frames: range) -> "FlowStore":
        """The pairs inside the consecutive ``frames``, indexed from ``frames.start``."""
        inside = [k for k, (i, j) in enumerate(self.pairs) if frames.start <= i and j < frames.stop]
        view = copy.copy(self)
        view.first = self.first + frames.start
        view.pairs = [(self.pairs[k][0] - frames.start, self.pairs[k][1] - frames.start) for k in inside]
        view.valid_fraction = {p: self.valid_fraction[self.pairs[k]] for p, k in zip(view.pairs, inside)}
        view.epipolar_agreement = [self.epipolar_agreement[k] for k in inside]
        return view

    def pose_confidence(self, frames: list) -> dict[str, float | None]:
        """Frame name -> :func:`frame_agreement` of ``frames`` (the SfM cameras' frames)."""
        confidence = frame_agreement(self.pairs, self.epipolar_agreement, len(frames))
        return {f.name: None if c is None else round(c, 4) for f, c in zip(frames, confidence)}


def _load_pair(root: Path, i: int, j: int) -> PairFlow:
    z = np.load(_pair_path(root, i, j))
    h, w = z["flow_ij"].shape[:2]
    unpack = lambda m: np.unpackbits(m)[: h * w].reshape(h, w).astype(bool)
    return PairFlow(i, j, z["flow_ij"].astype(np.float32), unpack(z["mask_ij"]),
                    z["flow_ji"].astype(np.float32), unpack(z["mask_ji"]))


def _user_masks(rec: Reconstruction, size: tuple[int, int]) -> list[np.ndarray | None]:
    """Per-frame static-scene masks from the SfM stage (True = usable), at depth resolution."""
    out = []
    for f in rec.cameras.frames:
        p = rec.root / "masks" / f"{f.name}.jpg.png"
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) if p.is_file() else None
        out.append(None if m is None else cv2.resize(m, size, interpolation=cv2.INTER_NEAREST) > 127)
    return out


def pair_masks(flow_ij, flow_ji, grey_i, grey_j, cam_i, cam_j, cfg: FlowConfig, user_i=None, user_j=None):
    """Validity masks of both directions of one pair (uint8 grey frames); for each direction the
    pixels whose flow is self-consistent and matches the images but is off its epipolar line
    (likely moving); and for each direction the share of those self-consistent vectors that lie
    on their epipolar lines (None without a baseline to draw them): how well the poses explain
    the flow."""
    masks, off_line, agreement = [], [], []
    for f_ab, f_ba, ga, gb, ca, cb, ua, ub in ((flow_ij, flow_ji, grey_i, grey_j, cam_i, cam_j, user_i, user_j),
                                               (flow_ji, flow_ij, grey_j, grey_i, cam_j, cam_i, user_j, user_i)):
        m = forward_backward_mask(f_ab, f_ba, cfg.fb_abs_px, cfg.fb_rel)
        if cfg.photometric_max > 0:
            m &= photometric_mask(ga, gb, f_ab, m, cfg.photometric_max, cfg.photometric_rel)
        d = epipolar_distance(f_ab, ca.K, cb.K, cb.cam_from_world @ np.linalg.inv(ca.cam_from_world))
        off = np.zeros_like(m) if d is None else m & (d >= cfg.epipolar_px)
        agreement.append(None if d is None else 1.0 - float(off.sum()) / max(int(m.sum()), 1))
        m &= ~off
        if ua is not None:
            m &= ua
        if ub is not None:
            x, y, _ = _landing(f_ab)
            landed = cv2.remap(ub.astype(np.uint8), x, y, cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            m &= landed > 0
        masks.append(m)
        off_line.append(off)
    return masks, off_line, agreement


def frame_agreement(pairs: list[tuple[int, int]], agreement: list[tuple], n_frames: int) -> list[float | None]:
    """Per frame, the median over the pair directions from it of :func:`pair_masks`' epipolar
    agreement (None where no direction has one): the pose's confidence."""
    per_frame = [[] for _ in range(n_frames)]
    for (i, j), (a_ij, a_ji) in zip(pairs, agreement):
        for k, a in ((i, a_ij), (j, a_ji)):
            if a is not None:
                per_frame[k].append(a)
    return [float(np.median(v)) if v else None for v in per_frame]


def _save_pair(root: Path, i: int, j: int, f_ij, f_ji, m_ij, m_ji) -> None:
    np.savez(_pair_path(root, i, j), flow_ij=f_ij.astype(np.float16), flow_ji=f_ji.astype(np.float16),
             mask_ij=np.packbits(m_ij), mask_ji=np.packbits(m_ji))


def _drop_moving(root: Path, i: int, j: int, moving: list[np.ndarray]) -> tuple[float, float]:
    """Drop from one stored pair the pixels its frames mark as moving; returns the valid shares."""
    pf = _load_pair(root, i, j)
    m_ij, m_ji = pf.mask_ij & ~moving[i], pf.mask_ji & ~moving[j]
    _save_pair(root, i, j, pf.flow_ij, pf.flow_ji, m_ij, m_ji)
    return float(m_ij.mean()), float(m_ji.mean())


def run(rec: Reconstruction, pairs: list[tuple[int, int]], work: Path, cfg: FlowConfig, upstream_key: str,
        progress: bool = True, threads: int = 0) -> tuple[FlowStore, str]:
    """Run (or reuse) the flow stage; pairs are computed ``threads`` at a time (0: one per core)."""
    stage = Stage(work, "flow", cfg, upstream_key)
    return stage.run(lambda root: compute_flow(rec, pairs, cfg, root, progress, threads), FlowStore)


def compute_flow(rec: Reconstruction, pairs: list[tuple[int, int]], cfg: FlowConfig, root: Path, progress: bool,
                 threads: int) -> dict:
    """Flow and masks of every pair into ``root`` (pair files and ``index.json``); returns the summary."""
    frames = rec.cameras.frames
    size = (rec.cameras.width, rec.cameras.height)
    use_fallback = cfg.fallback == "deepflow" and cfg.method != "deepflow"
    user = _user_masks(rec, size) if cfg.use_masks else [None] * len(frames)
    per_thread = threading.local()  # OpenCV's flow objects are not shared between threads

    @lru_cache(maxsize=64)
    def grey(k: int) -> np.ndarray:
        img = cv2.imread(str(rec.image_path(frames[k].name)), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CvdError(f"cannot read {rec.image_path(frames[k].name)}", hint="rerun the sfm stage")
        return img

    h, w = size[1], size[0]

    failed = threading.Event()  # set by the first pair that raises: the queued ones then stop at once

    def one_pair(pair: tuple[int, int]):
        """:func:`_flow_of_pair`, unless an earlier pair has failed."""
        if failed.is_set():
            raise CancelledError
        try:
            return _flow_of_pair(pair)
        except BaseException:
            failed.set()
            raise

    def _flow_of_pair(pair: tuple[int, int]):
        """Flow and masks of one pair, saved; returns its off-line pixels, valid shares and repaired share."""
        i, j = pair
        if not hasattr(per_thread, "estimate"):
            per_thread.estimate = flow_estimator(cfg)
            per_thread.deepflow = flow_estimator(FlowConfig(method="deepflow")) if use_fallback else None
        grey_i, grey_j = grey(i), grey(j)
        if cfg.match_exposure:
            grey_j = match_exposure(grey_i, grey_j)
        f_ij = per_thread.estimate(grey_i, grey_j)
        f_ji = per_thread.estimate(grey_j, grey_i)
        rep_ij = rep_ji = np.zeros((h, w), bool)
        share = None
        if per_thread.deepflow is not None and j - i <= FALLBACK_MAX_GAP:
            f_ij, f_ji, rep_ij, rep_ji = repair_flow(grey_i, grey_j, f_ij, f_ji, cfg, per_thread.deepflow)
            share = (rep_ij.mean() + rep_ji.mean()) / 2
        (m_ij, m_ji), (off_ij, off_ji), agreement = pair_masks(f_ij, f_ji, grey_i, grey_j, frames[i], frames[j],
                                                             cfg, user[i], user[j])
        _save_pair(root, i, j, f_ij, f_ji, m_ij, m_ji)
        # a fallback vector off its line drops itself, not its pixel everywhere
        return off_ij & ~rep_ij, off_ji & ~rep_ji, (float(m_ij.mean()), float(m_ji.mean())), share, tuple(agreement)

    moving = [np.zeros((h, w), bool) for _ in frames]
    fractions, repaired, agreement = [], [], []
    with ThreadPoolExecutor(max_workers=cpu_threads(threads)) as pool:
        # on Ctrl-C map's iterator cancels the queued pairs; on an error in a pair they stop at once too
        results = progress_bar(pool.map(one_pair, pairs), progress, total=len(pairs), desc="flow", unit="pair")
        # results first, so that the bar sees its last pair
        for (off_i, off_j, fraction, share, agrees), (i, j) in zip(results, pairs):
            moving[i] |= off_i
            moving[j] |= off_j
            fractions.append(fraction)
            agreement.append(agrees)
            if share is not None:
                repaired.append(share)
        if cfg.moving_per_frame:
            fractions = list(pool.map(lambda pair: _drop_moving(root, *pair, moving), pairs))
    write_json_atomic(root / "index.json", {"pairs": pairs, "valid_fraction": fractions,
                                            "epipolar_agreement": agreement})
    mean_valid = float(np.mean(fractions)) if fractions else 0.0
    if any(r > 0 for r in repaired):
        log.info("flow: DeepFlow fallback replaced failed vectors in %d of %d adjacent pairs (%.1f %% of their pixels)",
                 sum(r > 0 for r in repaired), len(repaired), 100 * float(np.mean(repaired)))
    return {"pairs": len(pairs), "mean_valid_fraction": mean_valid,
            "pose_confidence": FlowStore(root).pose_confidence(frames),
            "moving_fraction": float(np.mean([m.mean() for m in moving])) if moving else 0.0,
            "repaired_pairs": int(sum(r > 0 for r in repaired)),
            "repaired_fraction": float(np.mean(repaired)) if repaired else 0.0,  # of adjacent pairs
            "bytes": int(sum(p.stat().st_size for p in root.glob("*.npz")))}
