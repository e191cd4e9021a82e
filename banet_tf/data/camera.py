"""The focal length of each dataset's camera, and the effective focal length a network sees.

Metric depth from one image is metric for one camera: an object of size S at
depth Z spans `f * S / Z` pixels, so a network that learned depth from
apparent size at focal length `f_train` (in its input's pixels) reads an
image taken at `f` as depth `Z * f_train / f`. The model therefore records
the effective focal length of its training images, after cropping (which
does not change it) and half-sampling (which divides it by the factor), and
the runtime rescales its output for another camera
(`banet_tf.runtime.imaging.focal_scale`). Training stays in the dataset's
own camera: KITTI's and DIODE's each have one focal length, so there is
nothing to normalise, and the model's outputs stay those the paper trains.

Sources, as each dataset ships them:
- KITTI raw: `<date>/calib_cam_to_cam.txt`, `P_rect_02` (image_02) and
  `P_rect_03` (image_03), whose first entry is fx of the rectified images.
- KITTI depth selection: `intrinsics/<name>.txt`, the 3x3 camera matrix of
  the cropped image, row by row.
- DIODE: the published intrinsics of its scanner's camera, fx = 886.81 px
  at 1024x768.
- CSV: an optional fourth column `fx` (pixels of that row's image).
"""

from __future__ import annotations

import functools
import math
import os

import numpy as np

from banet_tf.data.index import DatasetError, DatasetFileError
from banet_tf.runtime.imaging import camera_matrix_fx, projection_fx
from banet_tf.textfiles import read_json, read_text

DIODE_FX = 886.81
# Beside a run's best.keras: the camera its training images had (`training_camera`).
CAMERA_FILE = "camera.json"
KITTI_P_RECT = {"image_02": "P_rect_02", "image_03": "P_rect_03"}
# Samples whose focal lengths differ by more than this are from several cameras.
SPREAD_TOLERANCE = 0.01


@functools.lru_cache(maxsize=64)
def kitti_calibration_fx(path: str) -> dict[str, float]:
    """`{"image_02": fx, "image_03": fx}` from a KITTI raw `calib_cam_to_cam.txt`.

    Raises:
        DatasetError: naming the file, when it is missing or lacks a well-formed `P_rect_02`/`P_rect_03`.
    """
    if not os.path.isfile(path):
        raise DatasetError(f"kitti: calibration file not found: {path} (KITTI raw ships one per date)")

    entries = {}
    for number, line in enumerate(read_text(path, DatasetFileError).splitlines(), start=1):
        key, colon, value = line.partition(":")
        if colon:
            entries.setdefault(key.strip(), (number, value))
    found = {}
    for camera, key in KITTI_P_RECT.items():
        if key not in entries:
            raise DatasetFileError(f"kitti: {path}: no {key} line (a KITTI raw calib_cam_to_cam.txt has "
                                   f"{' and '.join(KITTI_P_RECT.values())})")
        number, value = entries[key]
        found[camera] = projection_fx(value.split(), 12)
        if found[camera] is None:
            raise DatasetFileError(f"kitti: {path}:{number}: {key} is not 12 numbers with fx > 0 "
                                   f"(got {value.split()[:12]})")
    return found


def _is_focal_length(value) -> bool:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(float(value)) and value > 0
    except OverflowError:
        return False


def intrinsics_fx(path: str, source: str = "kitti") -> float:
    """fx of a 3x3 camera matrix written row by row (KITTI's depth-selection `intrinsics/<name>.txt`).

    Raises:
        DatasetError: naming the file (after `source`), when it is missing or not nine numbers with fx > 0.
    """
    if not os.path.isfile(path):
        raise DatasetError(f"{source}: intrinsics file not found: {path}")
    try:
        return camera_matrix_fx(path)
    except ValueError as error:
        raise DatasetFileError(f"{source}: {error}") from error


def parse_fx(cell: str, where: str) -> float:
    """A CSV `fx` cell (pixels, > 0); `DatasetError` naming `where` otherwise."""
    try:
        fx = float(cell)
    except ValueError:
        fx = float("nan")
    if not np.isfinite(fx) or fx <= 0:
        raise DatasetFileError(f"csv: {where}: fx must be a focal length in pixels > 0, got {cell.strip()!r}")
    return fx


def training_camera(samples, downsample: int) -> dict:
    """The camera a network trained on `samples` saw: `{"focal_px", "image_focal_px", "downsample", ...}`.

    `focal_px` is the effective focal length in network-input pixels (the
    images' median fx over `downsample`); `image_focal_px` the images' own.
    With no fx known for any sample, `focal_px` is None and the runtime
    cannot rescale; samples whose fx spread more than `SPREAD_TOLERANCE`
    are reported as `mixed` (their median is kept).
    """
    known = np.array([s.focal_px for s in samples if s.focal_px is not None], np.float64)
    if known.size == 0:
        return {"focal_px": None, "image_focal_px": None, "downsample": downsample, "samples_with_fx": 0}
    median = float(np.median(known))
    spread = float((known.max() - known.min()) / median)
    return {"focal_px": median / downsample, "image_focal_px": median, "downsample": downsample,
            "samples_with_fx": int(known.size), "fx_range": [float(known.min()), float(known.max())],
            "mixed": spread > SPREAD_TOLERANCE}


def describe_camera(camera: dict) -> str:
    """One line on the training camera, for the training log."""
    if camera["focal_px"] is None:
        return ("  camera: no sample records its focal length, so the model's depth cannot be rescaled for another "
                "camera (KITTI: calib_cam_to_cam.txt; csv: an fx column)")
    mixed = " (several cameras: their median)" if camera["mixed"] else ""
    return (f"  camera: fx {camera['image_focal_px']:.1f} px in the images{mixed}, "
            f"{camera['focal_px']:.1f} px in the network's input (half-sampled by {camera['downsample']})")


def read_camera(folder: str) -> dict | None:
    """The `CAMERA_FILE` of a run folder (or a model's folder), or None where there is none."""
    path = os.path.join(folder, CAMERA_FILE)
    if not os.path.isfile(path):
        return None
    camera = read_json(path, DatasetFileError)
    if not isinstance(camera, dict) or "focal_px" not in camera:
        raise DatasetFileError(f"{path} does not describe a camera (no focal_px)")
    focal = camera["focal_px"]
    if focal is not None and not _is_focal_length(focal):
        raise DatasetFileError(f"{path}: focal_px must be a focal length in pixels > 0 or null, got {focal!r}")
    return camera
