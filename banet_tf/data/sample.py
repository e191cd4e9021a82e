"""Procedural sample datasets written in the exact on-disk layouts of KITTI and DIODE.

    python -m banet_tf.data.sample --format kitti --out data/sample_kitti --count 200 --seed 0
    python -m banet_tf.data.sample --format diode --out data/sample_diode --count 40
    python -m banet_tf.data.sample --format middlebury --out data/middlebury

Scenes are ray-cast (`banet_tf.data.render`), so depth is exact, and their
textures shrink with distance as in a photograph. KITTI: streets with cars,
buildings and trees seen from 1.65 m, KITTI's intrinsics, two cameras 0.54 m
apart, LiDAR-like sparse ground truth (scan lines, 15-30 % of pixels, none in
the sky), drives whose first and last 5 frames have no ground truth, the
cropped 1000-image-style validation selection and an anonymous test set.
DIODE: indoor rooms with furniture and outdoor streets, dense depth with
holes in the validity mask. `middlebury` writes the real Middlebury 2014
scene that scikit-image ships as a one-sample DIODE-layout dataset.

The same seed writes the same bytes. numpy and cv2 only.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import math
import os
import sys
import time

import cv2
import numpy as np

from banet_tf import fileio
from banet_tf.data import render
from banet_tf.data.middlebury import load_motorcycle
from banet_tf.errors import run

# KITTI raw, 2011_09_26: the rectified left colour camera (P_rect_02).
KITTI_SIZE = (375, 1242)
KITTI_FX, KITTI_CX, KITTI_CY = 721.5377, 609.5593, 172.854
KITTI_BASELINE_M = 0.5372  # camera 02 to camera 03
KITTI_MAX_DEPTH_M = 80.0
KITTI_CROP = (352, 1216)  # depth_selection images
KITTI_NO_GT_FRAMES = 5  # at each end of a drive
KITTI_DATE = "2011_09_26"
KITTI_FRAME_STEP_M = 1.0  # 10 Hz at 36 km/h

DIODE_SIZE = (768, 1024)
DIODE_FX, DIODE_FY, DIODE_CX, DIODE_CY = 886.81, 927.06, 512.0, 384.0
DIODE_RANGE_M = {"indoors": 50.0, "outdoor": 300.0}


def kitti_camera(camera_index: int, z: float, fx: float = KITTI_FX) -> render.Camera:
    x = 0.0 if camera_index == 2 else KITTI_BASELINE_M
    return render.Camera(KITTI_SIZE[1], KITTI_SIZE[0], fx, fx, KITTI_CX, KITTI_CY, (x, 0.0, z))


def lidar_ground_truth(depth: np.ndarray, rng: np.random.Generator, fy: float, cy: float, cx: float,
                       line_rows: int = 2, keep: float = 0.9, max_depth_m: float = KITTI_MAX_DEPTH_M) -> np.ndarray:
    """Samples dense z-depth like an accumulated 64-line LiDAR: scan lines from +2 to -24.8 degrees.

    Returns:
        float32 depth in metres, 0 where there is no return (off the scan
        lines, dropped, sky, or beyond `max_depth_m`).
    """
    h, w = depth.shape
    columns = np.arange(w)
    mask = np.zeros((h, w), bool)
    for elevation in np.radians(np.linspace(2.0, -24.8, 64)):
        # Lines bow slightly away from the image centre, as projected LiDAR rings do.
        rows = cy - fy * math.tan(elevation) + 4.0 * ((columns - cx) / w) ** 2
        for offset in range(line_rows):
            r = np.round(rows + offset).astype(int)
            inside = (r >= 0) & (r < h)
            mask[r[inside], columns[inside]] = True
    mask &= rng.random((h, w)) < keep
    mask &= np.isfinite(depth) & (depth > 0) & (depth <= max_depth_m)
    return np.where(mask, depth, 0).astype(np.float32)


def depth_png16(depth_m: np.ndarray) -> np.ndarray:
    return np.round(np.clip(depth_m, 0, 255.99) * 256.0).astype(np.uint16)


def _write_png(path: str, image: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"Could not encode {path}")
    fileio.write_bytes(path, data.tobytes())


def _crop_box(size, crop):
    """KITTI's depth_selection crop: the bottom rows, centred horizontally."""
    (h, w), (ch, cw) = size, crop
    top, left = h - ch, (w - cw) // 2
    return top, left


def _write_intrinsics(path: str, fx: float, cx: float, cy: float) -> None:
    fileio.write_text(path, f"{fx:.6f} 0.000000 {cx:.6f} 0.000000 {fx:.6f} {cy:.6f} 0.000000 0.000000 1.000000\n")


@dataclasses.dataclass(frozen=True)
class _FrameJob:
    root: str
    split: str
    drive: int
    frames: int  # annotated frames of the drive
    frame: int
    drive_seed: int
    cameras_with_gt: tuple[int, ...]  # () for the frames without ground truth
    selection: bool
    fx: float = KITTI_FX


def _drive_name(drive: int) -> str:
    return f"{KITTI_DATE}_drive_{drive:04d}_sync"


def _render_kitti_frame(job: _FrameJob) -> list[float]:
    """Renders both cameras of one frame; returns the ground-truth density of each written depth map."""
    # The drive's scene depends on the drive seed only, so frames can render in any process.
    scene = render.street_scene(np.random.default_rng(job.drive_seed),
                                length_m=job.frames + 2 * KITTI_NO_GT_FRAMES + 80)
    rng = np.random.default_rng([job.drive_seed, job.frame])
    name = _drive_name(job.drive)
    raw = os.path.join(job.root, KITTI_DATE, name)
    annotated = os.path.join(job.root, "data_depth_annotated", job.split, name, "proj_depth", "groundtruth")
    selection = os.path.join(job.root, "depth_selection", "val_selection_cropped")
    densities = []
    for camera_index in (2, 3):
        camera = kitti_camera(camera_index, job.frame * KITTI_FRAME_STEP_M, job.fx)
        rgb, depth = render.render(scene, camera, rng)
        folder = f"image_{camera_index:02d}"
        _write_png(os.path.join(raw, folder, "data", f"{job.frame:010d}.png"), rgb[..., ::-1])
        if camera_index not in job.cameras_with_gt:
            continue
        gt = lidar_ground_truth(depth, rng, job.fx, KITTI_CY, KITTI_CX)
        densities.append(float((gt > 0).mean()))
        _write_png(os.path.join(annotated, folder, f"{job.frame:010d}.png"), depth_png16(gt))
        if job.selection and camera_index == 2:
            top, left = _crop_box(KITTI_SIZE, KITTI_CROP)
            crop = np.s_[top : top + KITTI_CROP[0], left : left + KITTI_CROP[1]]
            stem = f"{KITTI_DATE}_drive_{job.drive:04d}_sync_{{}}_{job.frame:010d}_image_02"
            _write_png(os.path.join(selection, "image", stem.format("image") + ".png"), rgb[crop][..., ::-1])
            _write_png(os.path.join(selection, "groundtruth_depth", stem.format("groundtruth_depth") + ".png"),
                       depth_png16(gt[crop]))
            sparse = lidar_ground_truth(depth, rng, job.fx, KITTI_CY, KITTI_CX, line_rows=1, keep=0.3)
            _write_png(os.path.join(selection, "velodyne_raw", stem.format("velodyne_raw") + ".png"),
                       depth_png16(sparse[crop]))
            _write_intrinsics(os.path.join(selection, "intrinsics", stem.format("image") + ".txt"),
                              job.fx, KITTI_CX - left, KITTI_CY - top)
    return densities


def _write_kitti_timestamps(root: str, drive: int, total: int) -> None:
    """The other sensors' folders and timestamps, as KITTI raw ships them."""
    stamps = "".join(f"{KITTI_DATE} 13:{frame // 600:02d}:{(frame // 10) % 60:02d}.{frame % 10}00000000\n"
                     for frame in range(total))
    for folder in ("image_02", "image_03", "oxts", "velodyne_points"):
        fileio.write_text(os.path.join(root, KITTI_DATE, _drive_name(drive), folder, "timestamps.txt"), stamps)


def _render_kitti_test(args) -> None:
    root, index, seed, fx = args
    rng = np.random.default_rng(seed)
    scene = render.street_scene(rng, length_m=80)
    rgb, _ = render.render(scene, kitti_camera(2, 0.0, fx), rng)
    top, left = _crop_box(KITTI_SIZE, KITTI_CROP)
    folder = os.path.join(root, "depth_selection", "test_depth_prediction_anonymous")
    _write_png(os.path.join(folder, "image", f"{index:010d}.png"),
               rgb[top : top + KITTI_CROP[0], left : left + KITTI_CROP[1]][..., ::-1])
    _write_intrinsics(os.path.join(folder, "intrinsics", f"{index:010d}.txt"), fx, KITTI_CX - left,
                      KITTI_CY - top)


def _write_kitti_calibration(root: str, fx: float = KITTI_FX) -> None:
    folder = os.path.join(root, KITTI_DATE)
    rows = (f"0.000000e+00 {fx:.6e} {KITTI_CY:.6e} 2.163791e-01 "
            "0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03")
    p2 = f"{fx:.6e} 0.000000e+00 {KITTI_CX:.6e} 4.485728e+01 {rows}"
    p3 = f"{fx:.6e} 0.000000e+00 {KITTI_CX:.6e} {-fx * KITTI_BASELINE_M + 44.857:.6e} {rows}"
    fileio.write_text(os.path.join(folder, "calib_cam_to_cam.txt"),
                      f"calib_time: 09-Jan-2012 13:57:47\nS_rect_02: {KITTI_SIZE[1]:.6e} {KITTI_SIZE[0]:.6e}\n"
                      f"P_rect_02: {p2}\nS_rect_03: {KITTI_SIZE[1]:.6e} {KITTI_SIZE[0]:.6e}\nP_rect_03: {p3}\n")
    fileio.write_text(os.path.join(folder, "calib_velo_to_cam.txt"),
                      "calib_time: 15-Mar-2012 11:37:16\nR: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 "
                      "7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02\n"
                      "T: -4.069766e-03 -7.631618e-02 -2.717806e-01\n")
    fileio.write_text(os.path.join(folder, "calib_imu_to_velo.txt"),
                      "calib_time: 25-May-2012 16:47:16\nR: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 "
                      "9.998898e-01 -1.482298e-02 2.024406e-03 1.482454e-02 9.998881e-01\n"
                      "T: -8.086759e-01 3.195559e-01 -7.997231e-01\n")


def _map(function, jobs, workers):
    if workers <= 1:
        return [function(job) for job in jobs]
    with concurrent.futures.ProcessPoolExecutor(workers) as pool:
        return list(pool.map(function, jobs, chunksize=max(1, len(jobs) // (8 * workers))))


def write_kitti_sample(out: str, count: int = 200, seed: int = 0, workers: int | None = None,
                       frames_per_drive: int = 40, focal_px: float = KITTI_FX) -> dict:
    """Writes `count` annotated KITTI samples (train + val, both cameras) under `out`.

    `focal_px` is the cameras' focal length (KITTI's by default): the same
    seed renders the same scenes through another lens, and the calibration
    and intrinsics files record it.

    About 80 % of the drives go to train and the rest to val; the val drives'
    camera-02 frames also form `depth_selection/val_selection_cropped`, and
    `max(1, count // 20)` anonymous test images are rendered from new scenes.

    Returns:
        Counts: `{"train", "val", "val_selection", "test", "gt_density"}`.
    """
    if count < 2:
        raise ValueError(f"count must be >= 2 (one train and one val sample). Received: count={count}")
    if not focal_px > 0:
        raise ValueError(f"focal_px must be > 0. Received: focal_px={focal_px}")
    workers = workers or min(2, os.cpu_count() or 1)
    frames = math.ceil(count / 2)
    drives = max(2, math.ceil(frames / frames_per_drive))
    val_drives = max(1, round(drives * 0.2))
    per_drive = [frames // drives + (1 if d < frames % drives else 0) for d in range(drives)]
    jobs = []
    for d, n in enumerate(per_drive):
        drive = d + 1
        split = "val" if d >= drives - val_drives else "train"
        total = n + 2 * KITTI_NO_GT_FRAMES
        for frame in range(total):
            if not KITTI_NO_GT_FRAMES <= frame < total - KITTI_NO_GT_FRAMES:
                cameras = ()
            elif count % 2 and d == drives - 1 and frame == total - KITTI_NO_GT_FRAMES - 1:
                cameras = (2,)  # an odd count: the last annotated frame has the left camera only
            else:
                cameras = (2, 3)
            jobs.append(_FrameJob(out, split, drive, n, frame, seed * 1000 + d, cameras, split == "val", focal_px))
        _write_kitti_timestamps(out, drive, total)
    tests = max(1, count // 20)
    results = _map(_render_kitti_frame, jobs, workers)
    _map(_render_kitti_test, [(out, i, seed * 1000 + 500 + i, focal_px) for i in range(tests)], workers)
    _write_kitti_calibration(out, focal_px)
    written = [(job, len(r)) for job, r in zip(jobs, results, strict=True)]
    return {
        "train": sum(n for job, n in written if job.split == "train"),
        "val": sum(n for job, n in written if job.split == "val"),
        "val_selection": sum(1 for job, n in written if job.selection and 2 in job.cameras_with_gt),
        "test": tests,
        "gt_density": float(np.mean([x for r in results for x in r])),
    }


def _diode_mask(depth: np.ndarray, rng: np.random.Generator, max_range_m: float) -> np.ndarray:
    """Valid where a return exists: not sky, within range, outside a few sensor holes."""
    h, w = depth.shape
    mask = np.isfinite(depth) & (depth > 0) & (depth <= max_range_m)
    holes = np.zeros((h, w), np.uint8)
    for _ in range(rng.integers(2, 7)):
        centre = (int(rng.integers(w)), int(rng.integers(h)))
        axes = (int(rng.integers(8, w // 12)), int(rng.integers(8, h // 12)))
        cv2.ellipse(holes, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return mask & (holes == 0)


def _diode_name(scene: int, scan: int, kind: str, k: int) -> str:
    return f"{scene:05d}_{scan:05d}_{kind}_{k:03d}_{(k * 10) % 1000:03d}"


def write_diode_scan(folder: str, stem: str, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> None:
    """One DIODE sample: `<stem>.png`, `<stem>_depth.npy` (h, w, 1) and `<stem>_depth_mask.npy` (h, w)."""
    _write_png(os.path.join(folder, f"{stem}.png"), rgb[..., ::-1])
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)[..., None]
    fileio.write_npy(os.path.join(folder, f"{stem}_depth.npy"), depth)
    fileio.write_npy(os.path.join(folder, f"{stem}_depth_mask.npy"), mask.astype(np.float32))


def _render_diode_scan(args) -> None:
    out, split, kind, scene_id, seed = args
    rng = np.random.default_rng(seed)
    h, w = DIODE_SIZE
    camera = render.Camera(w, h, DIODE_FX, DIODE_FY, DIODE_CX, DIODE_CY)
    scene = render.room_scene(rng) if kind == "indoors" else render.street_scene(rng, length_m=250, camera_height_m=1.5)
    rgb, depth = render.render(scene, camera, rng)
    mask = _diode_mask(depth, rng, DIODE_RANGE_M[kind])
    folder = os.path.join(out, split, kind, f"scene_{scene_id:05d}", f"scan_{scene_id:05d}")
    write_diode_scan(folder, _diode_name(scene_id, scene_id, kind, 0), rgb, depth, mask)


def write_diode_sample(out: str, count: int = 40, seed: int = 0, workers: int | None = None) -> dict:
    """Writes `count` DIODE scans, half indoors and half outdoor, 80 % train and 20 % val."""
    if count < 4:
        raise ValueError(f"count must be >= 4 (train and val, indoors and outdoor). Received: count={count}")
    workers = workers or min(2, os.cpu_count() or 1)
    jobs, counts = [], {}
    for i in range(count):
        kind = "indoors" if i % 2 == 0 else "outdoor"
        split = "val" if (i // 2) % 5 == 4 or i >= count - 2 else "train"
        jobs.append((out, split, kind, i + 1, seed * 1000 + i))
        counts[f"{split}/{kind}"] = counts.get(f"{split}/{kind}", 0) + 1
    _map(_render_diode_scan, jobs, workers)
    return counts


def write_middlebury_sample(out: str) -> dict:
    """The real Middlebury 2014 Motorcycle scene as one DIODE-layout indoor val scan."""
    rgb, depth = load_motorcycle()
    folder = os.path.join(out, "val", "indoors", "scene_00000", "scan_00000")
    write_diode_scan(folder, _diode_name(0, 0, "indoors", 0), rgb, depth, depth > 0)
    return {"val/indoors": 1}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m banet_tf.data.sample",
        description="Render a procedural depth dataset in the exact on-disk layout of KITTI or DIODE "
        "(or write the Middlebury scene shipped by scikit-image as a one-sample DIODE dataset).",
    )
    parser.add_argument("--format", required=True, choices=("kitti", "diode", "middlebury"), help="layout to write")
    parser.add_argument("--out", required=True, help="dataset root to write into (created if missing)")
    parser.add_argument("--count", type=int, default=None,
                        help="annotated samples to write: kitti train+val (default 200), diode scans (default 40); "
                             "ignored for middlebury")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed; the same seed writes the same files (default 0)")
    parser.add_argument("--workers", type=int, default=None, help="render processes (default: min(2, CPUs))")
    parser.add_argument("--focal-px", type=float, default=KITTI_FX,
                        help=f"kitti only: the cameras' focal length in pixels (default KITTI's, {KITTI_FX}); the "
                             "same seed renders the same scenes through another lens")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        if args.format == "kitti":
            counts = write_kitti_sample(args.out, args.count or 200, args.seed, args.workers, focal_px=args.focal_px)
        elif args.format == "diode":
            counts = write_diode_sample(args.out, args.count or 40, args.seed, args.workers)
        else:
            counts = write_middlebury_sample(args.out)
    except ValueError as error:
        parser.error(str(error))
    print(f"wrote {args.format} sample to {os.path.abspath(args.out)} in {time.perf_counter() - start:.1f} s: {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
