"""Exhaustive against sequential feature matching, GLOMAP's track budget and the camera model, timed, with the pose accuracy.

    cvd synth runs/sfm_bench/gt --scene orbit --frames 60 --size 640x360 --seed 622
    cvd process runs/sfm_bench/gt/frames --out runs/sfm_bench/out --stop-after frames
    python examples/bench_sfm_matching.py runs/sfm_bench/out/work/frames/sfm runs/sfm_bench/gt
    python examples/bench_sfm_matching.py IMAGES GT --matching window20 --tracks-per-view 0 300 600
    python examples/bench_sfm_matching.py IMAGES GT --matching window10 --camera-models SIMPLE_RADIAL SIMPLE_PINHOLE --distort -0.02

For each matching (``exhaustive``; ``windowN``: each frame with the next N, as the sfm stage
runs it; ``quadraticN``: COLMAP's quadratic overlap, only the pairs at gaps 2^k for k < N, which
the stage used until it failed on orbit 502; ``bothN``: the two together) the SfM images are matched into a fresh COLMAP
database, which is then mapped with GLOMAP once per camera model (SIMPLE_RADIAL by default) and
track budget (``sfm.tracks_per_view``; 0 keeps every track). ``--distort K`` first gives the
images a lens distortion with the radial coefficient K (COLMAP's SIMPLE_RADIAL, at the true
focal length; :func:`cvd.synth.camera.distort_radial`). Prints the seconds of feature
extraction, matching and mapping, the mean reprojection error and the camera's distortion, and
the median relative rotation error, ATE (percent of the trajectory) and focal length error
against the ground truth.
"""

from __future__ import annotations

import argparse
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import cv2  # noqa: F401  -- before pycolmap (see cvd/sfm.py)
import numpy as np
import pycolmap  # isort: skip

from cvd.errors import CvdError
from cvd.geometry import rescale_intrinsics
from cvd.metrics import pose_metrics
from cvd.result import ResultFolder
from cvd.sfm import CAMERA_MODELS, distortion_shift_px, set_camera_model
from cvd.synth.camera import distort_radial


SEQUENTIAL = {"window": (False,), "quadratic": (True,), "both": (False, True)}  # COLMAP's quadratic_overlap per pass


def distorted_copy(images: Path, gt: ResultFolder, k: float, out: Path) -> Path:
    """The SfM images as a lens with radial coefficient ``k`` and the true intrinsics records them."""
    out.mkdir()
    cams = gt.read_cameras()
    for path in sorted(images.glob("*.jpg")):
        img = cv2.imread(str(path))
        K = rescale_intrinsics(cams.frames[0].K, (cams.width, cams.height), (img.shape[1], img.shape[0]))
        cv2.imwrite(str(out / path.name), distort_radial(img, K, k), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return out


def run(images: Path, gt: ResultFolder, matching: str, models: list[str], budgets: list[int], work: Path,
        threads: int, distort: float) -> Iterator[str]:
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    if distort:
        images = distorted_copy(images, gt, distort, work / "images")
    db = work / "database.db"
    names = sorted(p.name for p in images.glob("*.jpg"))
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.sift.max_num_features = 4096
    t0 = time.perf_counter()
    pycolmap.extract_features(db, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = threads
    if matching == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=options, device=pycolmap.Device.cpu)
    else:
        kind = matching.rstrip("0123456789")
        for quadratic in SEQUENTIAL[kind]:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = int(matching.removeprefix(kind))
            pairing.quadratic_overlap = quadratic
            pycolmap.match_sequential(db, matching_options=options, pairing_options=pairing, device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    for model in models:
        for budget in budgets:
            mapping = pycolmap.GlobalPipelineOptions()
            mapping.num_threads = threads
            if budget > 0:
                mapping.mapper.track_required_tracks_per_view = budget
            sparse, copy = work / f"sparse_{model}_tracks{budget}", work / f"database_{model}_tracks{budget}.db"
            sparse.mkdir()
            shutil.copy(db, copy)  # each mapping starts from the same matches
            if model != reader.camera_model:
                set_camera_model(copy, model)
            t3 = time.perf_counter()
            recs = pycolmap.global_mapping(copy, images, sparse, mapping)
            t4 = time.perf_counter()
            yield (f"{matching:10s} extract {t1 - t0:5.1f} s  match {t2 - t1:5.1f} s  {model:14s} tracks/view "
                   f"{budget or 'all':>4}  map {t4 - t3:5.1f} s  {_accuracy(recs, names, gt)}")


def _accuracy(recs: dict, names: list[str], gt: ResultFolder) -> str:
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    gt_cams = gt.read_cameras()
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
    ap.add_argument("--distort", type=float, default=0.0, metavar="K",
                    help="give the images this radial distortion coefficient first (default 0: as they are)")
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
        kind = matching.rstrip("0123456789")
        if matching != "exhaustive" and (kind not in SEQUENTIAL or kind == matching):
            ap.error(f"unknown matching {matching!r}: exhaustive, windowN, quadraticN or bothN")
    unknown = [m for m in args.camera_models if m not in CAMERA_MODELS[1:]]
    if unknown:
        ap.error(f"unknown camera model {unknown[0]!r}: choose from {', '.join(CAMERA_MODELS[1:])}")
    if min(args.tracks_per_view) < 0:
        ap.error("--tracks-per-view must be >= 0 (0: every track)")
    for matching in args.matching:
        for line in run(args.images, ResultFolder(args.gt), matching, args.camera_models, args.tracks_per_view,
                        args.work / matching, args.threads, args.distort):
            print(line, flush=True)


if __name__ == "__main__":
    main()
