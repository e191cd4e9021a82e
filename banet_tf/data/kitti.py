"""KITTI depth prediction (Uhrig et al., 3DV 2017): the layouts as KITTI ships them.

`data_root` holds the downloads extracted side by side:

    <data_root>/
      2011_09_26/                                   KITTI raw, by date
        calib_cam_to_cam.txt ...
        2011_09_26_drive_0001_sync/image_02/data/0000000005.png   (and image_03, oxts, ...)
      data_depth_annotated/{train,val}/2011_09_26_drive_0001_sync/
        proj_depth/groundtruth/image_02/0000000005.png            uint16, metres x 256, 0 = none
      depth_selection/
        val_selection_cropped/{image,groundtruth_depth,velodyne_raw,intrinsics}/
        test_depth_prediction_anonymous/{image,intrinsics}/

The first and last 5 frames of a drive have no ground truth; raw frames
without ground truth are not samples. Each sample's focal length comes from
its date's `calib_cam_to_cam.txt` or its `intrinsics/<name>.txt`
(`banet_tf.data.camera`), and is None where that file is absent. Any of the three parts can live
elsewhere (`raw_root`, `annotated_root`, `selection_root`).

Splits: `train` and `val` (annotated depth + raw RGB, both cameras),
`val_selection` (the 1000 cropped 352x1216 val images) and `test` (the 500
anonymous test images, no depth).
"""

from __future__ import annotations

import glob
import os

from banet_tf.data.camera import intrinsics_fx, kitti_calibration_fx
from banet_tf.data.index import BadSample, DatasetError, DatasetIndex, Sample, require_folder, validate

SPLITS = ("train", "val", "val_selection", "test")
CAMERAS = ("image_02", "image_03")
MAX_DEPTH_M = 80.0
_LAYOUT = ("the KITTI downloads side by side: the raw drives by date (2011_09_26/...), "
           "data_depth_annotated/ and depth_selection/")


def _roots(data_root, raw_root, annotated_root, selection_root):
    return (
        raw_root or data_root,
        annotated_root or os.path.join(data_root, "data_depth_annotated"),
        selection_root or os.path.join(data_root, "depth_selection"),
    )


def index_kitti(data_root: str, split: str = "train", raw_root: str | None = None,
                annotated_root: str | None = None, selection_root: str | None = None,
                cameras=CAMERAS, validation: str = "headers", skip_bad: bool = False,
                max_depth_m: float = MAX_DEPTH_M, progress: bool = True,
                write_cache: bool = True) -> DatasetIndex:
    """Indexes one KITTI split.

    Args:
        data_root: The folder holding the downloads (see the module docstring).
        split: One of `SPLITS`.
        raw_root, annotated_root, selection_root: Override where KITTI raw,
            `data_depth_annotated` and `depth_selection` are.
        cameras: Which cameras of train/val to use.
        validation, skip_bad, write_cache: See `banet_tf.data.index.validate`.
        max_depth_m: Ground truth beyond this is invalid.

    Raises:
        DatasetError: a missing folder, no samples, or a bad sample.
    """
    if split not in SPLITS:
        raise ValueError(f"Unknown KITTI split {split!r}. Valid splits: {', '.join(SPLITS)}.")
    if not os.path.isdir(data_root):
        raise DatasetError(f"kitti: data root not found: {data_root} (expected {_LAYOUT})")
    raw, annotated, selection = _roots(data_root, raw_root, annotated_root, selection_root)
    bad_cameras = sorted(set(cameras) - set(CAMERAS))
    if bad_cameras or not cameras:
        raise ValueError(f"Unknown KITTI camera(s) {bad_cameras or list(cameras)}. "
                         f"Valid cameras: {', '.join(CAMERAS)}.")
    if split in ("train", "val"):
        candidates, missing, root = _annotated(raw, annotated, split, cameras, max_depth_m)
    elif split == "val_selection":
        candidates, missing, root = _val_selection(selection, max_depth_m)
    else:
        candidates, missing, root = _test(selection)
    if not candidates and not missing:
        raise DatasetError(f"kitti {split}: no samples found under {root} (expected {_LAYOUT})")
    return validate("kitti", split, root, candidates, missing, validation, skip_bad, progress=progress,
                    write_cache=write_cache)


def _annotated(raw, annotated, split, cameras, max_depth_m):
    folder = os.path.join(annotated, split)
    require_folder(folder, "kitti", f"data_depth_annotated/{split}/<date>_drive_<n>_sync/... ({_LAYOUT})")
    candidates, missing = [], []
    for drive_dir in sorted(glob.glob(os.path.join(folder, "*_drive_*_sync"))):
        drive = os.path.basename(drive_dir)
        date = drive[:10]
        calibration = os.path.join(raw, date, "calib_cam_to_cam.txt")
        focal = kitti_calibration_fx(calibration) if os.path.isfile(calibration) else {}
        for camera in cameras:
            for depth in sorted(glob.glob(os.path.join(drive_dir, "proj_depth", "groundtruth", camera, "*.png"))):
                frame = os.path.basename(depth)
                image = os.path.join(raw, date, drive, camera, "data", frame)
                if not os.path.isfile(image):
                    missing.append(BadSample(depth,
                                             f"no RGB counterpart: {image} is missing (KITTI raw {date}/{drive})"))
                    continue
                candidates.append(Sample(f"{drive}/{camera}/{frame[:-4]}", image, depth, max_depth_m=max_depth_m,
                                         focal_px=focal.get(camera)))
    return candidates, missing, folder


def _val_selection(selection, max_depth_m):
    folder = os.path.join(selection, "val_selection_cropped")
    require_folder(os.path.join(folder, "image"), "kitti", f"depth_selection/val_selection_cropped/image/ ({_LAYOUT})")
    candidates, missing = [], []
    images = sorted(glob.glob(os.path.join(folder, "image", "*.png")))
    expected_depths = set()
    for image in images:
        name = os.path.basename(image)
        if "_sync_image_" not in name:
            missing.append(BadSample(image, "name does not follow <drive>_sync_image_<frame>_image_0X.png"))
            continue
        depth = os.path.join(folder, "groundtruth_depth", name.replace("_sync_image_", "_sync_groundtruth_depth_", 1))
        expected_depths.add(depth)
        if not os.path.isfile(depth):
            missing.append(BadSample(image, f"no ground-truth counterpart: {depth} is missing"))
            continue
        candidates.append(Sample(name[:-4], image, depth, max_depth_m=max_depth_m,
                                 focal_px=_selection_fx(folder, name)))
    for depth in sorted(glob.glob(os.path.join(folder, "groundtruth_depth", "*.png"))):
        if depth not in expected_depths:
            missing.append(BadSample(depth, "no image counterpart in val_selection_cropped/image/"))
    return candidates, missing, folder


def _test(selection):
    folder = os.path.join(selection, "test_depth_prediction_anonymous")
    require_folder(os.path.join(folder, "image"), "kitti",
                   f"depth_selection/test_depth_prediction_anonymous/image/ ({_LAYOUT})")
    images = sorted(glob.glob(os.path.join(folder, "image", "*.png")))
    return [Sample(os.path.basename(p)[:-4], p, None, focal_px=_selection_fx(folder, os.path.basename(p)))
            for p in images], [], folder


def _selection_fx(folder: str, image_name: str) -> float | None:
    """fx from a depth-selection image's `intrinsics/<name>.txt`, None where the file is absent."""
    path = os.path.join(folder, "intrinsics", image_name[:-4] + ".txt")
    return intrinsics_fx(path) if os.path.isfile(path) else None
