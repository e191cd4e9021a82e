"""DIODE (Vasiljevic et al., 2019): dense indoor and outdoor depth, as DIODE ships it.

    <data_root>/{train,val}/{indoors,outdoor}/scene_XXXXX/scan_XXXXX/
        <id>.png              1024x768 RGB
        <id>_depth.npy        768x1024x1 float32, metres
        <id>_depth_mask.npy   768x1024, 1 = valid

A pixel is valid where the mask is set, the depth is > 0 and within the
scene type's range: 50 m indoors, 300 m outdoors (the paper's ranges).
Every image has the published focal length of DIODE's camera
(`banet_tf.data.camera.DIODE_FX`).
"""

from __future__ import annotations

import glob
import os

from banet_tf.data.camera import DIODE_FX
from banet_tf.data.index import BadSample, DatasetError, DatasetIndex, Sample, require_folder, validate

SPLITS = ("train", "val")
SCENE_TYPES = ("indoors", "outdoor", "all")
MAX_DEPTH_M = {"indoors": 50.0, "outdoor": 300.0}
_LAYOUT = "{train,val}/{indoors,outdoor}/scene_*/scan_*/ with <id>.png, <id>_depth.npy, <id>_depth_mask.npy"


def index_diode(data_root: str, split: str = "train", scene_type: str = "all", validation: str = "headers",
                skip_bad: bool = False, progress: bool = True, write_cache: bool = True) -> DatasetIndex:
    """Indexes one DIODE split of one scene type (or both, `"all"`).

    Raises:
        DatasetError: a missing folder, no samples, or a bad sample.
    """
    if split not in SPLITS:
        raise ValueError(f"Unknown DIODE split {split!r}. Valid splits: {', '.join(SPLITS)}.")
    if scene_type not in SCENE_TYPES:
        raise ValueError(f"Unknown DIODE scene type {scene_type!r}. Valid scene types: {', '.join(SCENE_TYPES)}.")
    if not os.path.isdir(data_root):
        raise DatasetError(f"diode: data root not found: {data_root} (expected {_LAYOUT})")
    split_dir = os.path.join(data_root, split)
    require_folder(split_dir, "diode", _LAYOUT)
    kinds = ("indoors", "outdoor") if scene_type == "all" else (scene_type,)
    candidates, missing = [], []
    for kind in kinds:
        folder = os.path.join(split_dir, kind)
        if scene_type != "all":
            require_folder(folder, "diode", _LAYOUT)
        scans = sorted(glob.glob(os.path.join(folder, "scene_*", "scan_*")))
        for scan in scans:
            images = set()
            for image in sorted(glob.glob(os.path.join(scan, "*.png"))):
                stem = image[:-4]
                images.add(stem)
                depth, mask = stem + "_depth.npy", stem + "_depth_mask.npy"
                absent = [p for p in (depth, mask) if not os.path.isfile(p)]
                if absent:
                    missing.append(BadSample(image, f"no counterpart: {', '.join(absent)} missing"))
                    continue
                name = os.path.relpath(stem, split_dir)
                candidates.append(Sample(name, image, depth, mask, max_depth_m=MAX_DEPTH_M[kind],
                                         focal_px=DIODE_FX))
            for depth in sorted(glob.glob(os.path.join(scan, "*_depth.npy"))):
                if depth[: -len("_depth.npy")] not in images:
                    image = f"{depth[:-len('_depth.npy')]}.png"
                    missing.append(BadSample(depth, f"no image counterpart: {image} is missing"))
    if not candidates and not missing:
        raise DatasetError(f"diode {split}/{scene_type}: no samples found under {split_dir} (expected {_LAYOUT})")
    return validate("diode", f"{split}/{scene_type}", split_dir, candidates, missing, validation, skip_bad,
                    progress=progress, write_cache=write_cache)
