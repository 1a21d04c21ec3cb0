"""Exhaustive against sequential feature matching, GLOMAP's track budget and the camera model, timed, with the pose accuracy.

    cvd synth runs/sfm_bench/gt --scene orbit --frames 60 --size 640x360 --seed 622
    cvd process runs/sfm_bench/gt/frames --out runs/sfm_bench/out --stop-after frames
    python examples/bench_sfm_matching.py runs/sfm_bench/out/work/frames/sfm runs/sfm_bench/gt
    python examples/bench_sfm_matching.py IMAGES GT --matching window20 --tracks-per-view 0 300 600
    python examples/bench_sfm_matching.py IMAGES GT --matching window10 --camera-models SIMPLE_RADIAL SIMPLE_PINHOLE --distort -0.02
    python examples/bench_sfm_matching.py IMAGES GT --matching window20 --max-features 4096 2048 1024
    python examples/bench_sfm_matching.py IMAGES GT --matching window20 --ba-rounds 3 2 1

The SfM images' features are extracted once per ``--max-features`` value (SIFT features per
image, ``sfm.max_features``; 4096 by default) (``--distort K`` first gives the images a lens
distortion with the radial coefficient K: COLMAP's SIMPLE_RADIAL at the true focal length,
:func:`cvd.synth.camera.distort_radial`). For each matching (``exhaustive``; ``windowN``: each
frame with the next N, as the sfm stage runs it; ``quadraticN``: COLMAP's quadratic overlap, only
the pairs at gaps 2^k for k < N, which the stage used until it failed on orbit 502; ``bothN``:
the two together) a copy of that database is matched and then mapped with GLOMAP once per camera
model (SIMPLE_RADIAL by default), track budget (``sfm.tracks_per_view``; 0 keeps every
track) and number of bundle-adjustment rounds (``--ba-rounds``, GLOMAP's ``ba_num_iterations``).
Prints the seconds of feature extraction, of matching and of mapping, the mean reprojection
error and the camera's distortion, and the median relative rotation error, ATE (percent of the
trajectory) and focal length error against the ground truth.
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import cv2  # noqa: F401  -- before pycolmap (see cvd/sfm.py)
import numpy as np
import pycolmap  # isort: skip

from cvd.errors import CvdError
from cvd.geometry import rescale_intrinsics
from cvd.metrics import pose_metrics
from cvd.result import Cameras, ResultFolder
from cvd.sfm import CAMERA_MODELS, distortion_shift_px, set_camera_model
from cvd.synth.camera import distort_radial


SEQUENTIAL = {"window": (False,), "quadratic": (True,), "both": (False, True)}  # COLMAP's quadratic_overlap per pass


def distorted_copy(images: Path, cams: Cameras, k: float, out: Path) -> Path:
    """The SfM images as a lens with radial coefficient ``k`` and the true intrinsics records them."""
    out.mkdir()
    paths = sorted(images.glob("*.jpg"))
    h, w = cv2.imread(str(paths[0])).shape[:2]
    K = rescale_intrinsics(cams.frames[0].K, (cams.width, cams.height), (w, h))
    for path in paths:
        cv2.imwrite(str(out / path.name), distort_radial(cv2.imread(str(path)), K, k), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return out


def sequential_passes(matching: str) -> list[tuple[int, bool]] | None:
    """(overlap, quadratic_overlap) of each sequential matching pass of a matching name; None for
    exhaustive matching. Raises ValueError for an unknown name."""
    if matching == "exhaustive":
        return None
    kind = matching.rstrip("0123456789")
    if kind not in SEQUENTIAL or kind == matching:
        raise ValueError(f"unknown matching {matching!r}: exhaustive, windowN, quadraticN or bothN")
    return [(int(matching.removeprefix(kind)), quadratic) for quadratic in SEQUENTIAL[kind]]


def extract(images: Path, db: Path, threads: int, max_features: int) -> list[str]:
    """At most ``max_features`` SIFT features of every image into a new database with one
    SIMPLE_RADIAL camera; the image names."""
    names = sorted(p.name for p in images.glob("*.jpg"))
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.sift.max_num_features = max_features
    pycolmap.extract_features(db, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    return names


def run(images: Path, features: Path, names: list[str], cams: Cameras, matching: str, models: list[str],
        budgets: list[int], ba_rounds: list[int], work: Path, threads: int) -> Iterator[str]:
    """Match a copy of the ``features`` database as ``matching`` says, then map it once per camera
    model, budget and number of GLOMAP bundle-adjustment rounds."""
    work.mkdir()
    db = work / "database.db"
    shutil.copy(features, db)
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = threads
    t1 = time.perf_counter()
    passes = sequential_passes(matching)
    if passes is None:
        pycolmap.match_exhaustive(db, matching_options=options, device=pycolmap.Device.cpu)
    for overlap, quadratic in passes or []:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = overlap
        pairing.quadratic_overlap = quadratic
        pycolmap.match_sequential(db, matching_options=options, pairing_options=pairing, device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    for model, budget, rounds in itertools.product(models, budgets, ba_rounds):
        mapping = pycolmap.GlobalPipelineOptions()
        mapping.num_threads = threads
        mapping.mapper.ba_num_iterations = rounds
        if budget > 0:
            mapping.mapper.track_required_tracks_per_view = budget
        name = f"{model}_tracks{budget}_ba{rounds}"
        sparse, copy = work / f"sparse_{name}", work / f"database_{name}.db"
        sparse.mkdir()
        shutil.copy(db, copy)  # each mapping starts from the same matches
        if model != "SIMPLE_RADIAL":  # the camera extract() created
            set_camera_model(copy, model)
        t3 = time.perf_counter()
        recs = pycolmap.global_mapping(copy, images, sparse, mapping)
        t4 = time.perf_counter()
        yield (f"{matching:10s} match {t2 - t1:5.1f} s  {model:14s} tracks/view {budget or 'all':>4}  "
               f"BA rounds {rounds}  map {t4 - t3:5.1f} s  {_accuracy(recs, names, cams)}")


def _mean_keypoints(db: Path) -> float:
    with sqlite3.connect(db) as con:
        return float(con.execute("SELECT AVG(rows) FROM keypoints").fetchone()[0])


def _accuracy(recs: dict, names: list[str], gt_cams: Cameras) -> str:
    if not recs:
        return "mapping failed (no reconstruction)"
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    keep = [k for k, n in enumerate(names) if n in by_name]
    pred = np.stack([np.vstack([by_name[names[k]].cam_from_world().matrix(), [0, 0, 0, 1]]) for k in keep])
    poses = pose_metrics(pred, gt_cams.poses()[keep])
    cam = next(iter(rec.cameras.values()))
    focal = cam.params[0] * gt_cams.width / cam.width
    return (f"registered {len(keep)}/{len(names)}  reprojection {rec.compute_mean_reprojection_error():.4f} px  "
            f"distortion {distortion_shift_px(cam):5.2f} px  rotation {poses['rotation_error_deg_median']:.4f} deg  "
            f"ATE {poses['ate_percent']:.4f} %  focal {100 * (focal / gt_cams.frames[0].K[0, 0] - 1):+.2f} %")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", type=Path, help="SfM images (OUT/work/frames/sfm of a cvd process run)")
    ap.add_argument("gt", type=Path, help="ground-truth result folder of the same clip (cvd synth)")
    ap.add_argument("--matching", nargs="+", default=["exhaustive", "window20", "quadratic20"],
                    help="exhaustive, windowN, quadraticN or bothN (default: exhaustive window20 quadratic20)")
    ap.add_argument("--tracks-per-view", type=int, nargs="+", default=[600], metavar="N",
                    help="GLOMAP track budgets to map with (0: every track; the sfm stage's default is 600)")
    ap.add_argument("--camera-models", nargs="+", default=["SIMPLE_RADIAL"], metavar="MODEL",
                    help="COLMAP camera models to map with, each from the same matches (default: SIMPLE_RADIAL)")
    ap.add_argument("--ba-rounds", type=int, nargs="+", default=[3], metavar="N",
                    help="GLOMAP bundle-adjustment rounds (mapper.ba_num_iterations) to map with (default: 3, GLOMAP's)")
    ap.add_argument("--distort", type=float, default=0.0, metavar="K",
                    help="give the images this radial distortion coefficient first (default 0: as they are)")
    ap.add_argument("--max-features", type=int, nargs="+", default=[4096], metavar="N",
                    help="SIFT features per image to extract, one database each (the sfm stage's default is 4096)")
    ap.add_argument("--work", type=Path, default=Path("runs/sfm_matching"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if not any(args.images.glob("*.jpg")):
        ap.error(f"no .jpg images in {args.images} (pass OUT/work/frames/sfm of a cvd process run)")
    try:
        ResultFolder(args.gt).require()
    except CvdError as e:
        ap.error(str(e))
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    for matching in args.matching:
        try:
            sequential_passes(matching)
        except ValueError as e:
            ap.error(str(e))
    unknown = [m for m in args.camera_models if m not in CAMERA_MODELS[1:]]
    if unknown:
        ap.error(f"unknown camera model {unknown[0]!r}: choose from {', '.join(CAMERA_MODELS[1:])}")
    if min(args.max_features) < 1:
        ap.error("--max-features must be >= 1")
    if min(args.ba_rounds) < 1:
        ap.error("--ba-rounds must be >= 1")
    if min(args.tracks_per_view) < 0:
        ap.error("--tracks-per-view must be >= 0 (0: every track)")
    cams = ResultFolder(args.gt).read_cameras()
    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    images = distorted_copy(args.images, cams, args.distort, args.work / "images") if args.distort else args.images
    for max_features in args.max_features:
        work = args.work / f"features{max_features}"
        work.mkdir()
        t0 = time.perf_counter()
        names = extract(images, work / "features.db", args.threads, max_features)
        keypoints = _mean_keypoints(work / "features.db")
        print(f"max features {max_features}: extraction {time.perf_counter() - t0:.1f} s, "
              f"{keypoints:.0f} keypoints per image", flush=True)
        for matching in args.matching:
            for line in run(images, work / "features.db", names, cams, matching, args.camera_models,
                            args.tracks_per_view, args.ba_rounds, work / matching, args.threads):
                print(line, flush=True)


if __name__ == "__main__":
    main()
