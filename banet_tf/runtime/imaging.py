"""Fitting camera images to a fixed network input, and writing depth maps.

numpy and cv2 only, so that the device side shares it without TensorFlow.
"""

from __future__ import annotations

import dataclasses
import os

import cv2
import numpy as np

from banet_tf import fileio
from banet_tf.data.image_header import image_header
from banet_tf.errors import InputError, MissingFileError
from banet_tf.textfiles import read_text

# KITTI's convention for depth PNGs: uint16, metres = value / 256, 0 = none.
DEPTH_PNG_SCALE = 256.0
_UINT16_MAX_M = 65535 / DEPTH_PNG_SCALE


@dataclasses.dataclass(frozen=True)
class Placement:
    """Where an image sits inside the padded network input.

    Args:
        image_size: `(h, w)` of the original image.
        valid_size: `(h, w)` of the resized image inside the input; the rest
            of the input, bottom and right, is zero padding.
    """

    image_size: tuple[int, int]
    valid_size: tuple[int, int]


def fit_to_input(image: np.ndarray, input_size: tuple[int, int]) -> tuple[np.ndarray, Placement]:
    """Resizes an RGB image to fit `input_size` (aspect kept) and zero-pads it.

    Args:
        image: (h, w, 3) uint8 or float RGB.
        input_size: `(H, W)` of the network.

    Returns:
        `(network_input, placement)`: (H, W, 3) float32 in [0, 255], and what
        `restore_to_image` needs to map a prediction back.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"Expected an (h, w, 3) RGB image. Received: shape={image.shape}")
    h, w = image.shape[:2]
    in_h, in_w = input_size
    scale = min(in_h / h, in_w / w)
    valid = (max(1, min(in_h, round(h * scale))), max(1, min(in_w, round(w * scale))))
    resized = cv2.resize(image, (valid[1], valid[0]), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    padded = np.zeros((in_h, in_w, 3), np.float32)
    padded[: valid[0], : valid[1]] = resized
    return padded, Placement(image_size=(h, w), valid_size=valid)


def restore_to_image(depth: np.ndarray, placement: Placement) -> np.ndarray:
    """Crops the padding off a (H, W) or (H, W, 1) prediction and resizes it bilinearly to the image."""
    depth = np.asarray(depth, np.float32).reshape(depth.shape[0], depth.shape[1])
    crop = depth[: placement.valid_size[0], : placement.valid_size[1]]
    h, w = placement.image_size
    return cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR)


def camera_matrix_fx(path: str) -> float:
    """fx of a 3x3 camera matrix written row by row in a text file (KITTI's `intrinsics/*.txt`).

    Raises:
        ValueError: naming the file, when it is not nine numbers with fx > 0 (OSError when it cannot be read).
    """
    values = read_text(path, InputError).split()
    fx = projection_fx(values, 9)
    if fx is None:
        raise ValueError(f"{path} is not a 3x3 camera matrix with fx > 0, row by row (got {values[:9]})")
    return fx


def projection_fx(values: list[str], count: int) -> float | None:
    """fx, the first of `count` numbers of a camera matrix written row by row; None unless exactly that with fx > 0."""
    try:
        numbers = [float(v) for v in values]
    except ValueError:
        return None
    return numbers[0] if len(numbers) == count and np.isfinite(numbers).all() and numbers[0] > 0 else None


def focal_scale(focal_px: float, placement: Placement, training_focal_px: float) -> float:
    """The factor that turns the network's depth of an image taken at `focal_px` into metres.

    The network reads depth from apparent size as if its input had the
    training camera's focal length `training_focal_px` (in input pixels,
    `banet_tf.data.camera`). Fitted to the input, an image of focal length
    `focal_px` has `focal_px * valid_w / w` there, and an object at depth Z
    looks as one at `Z * training_focal_px / (that)` would: its true depth is
    the prediction times `focal_px * valid_w / (w * training_focal_px)`.
    """
    for name, value in (("focal_px", focal_px), ("training_focal_px", training_focal_px)):
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a focal length in pixels > 0. Received: {name}={value!r}")
    return float(focal_px) * placement.valid_size[1] / (placement.image_size[1] * float(training_focal_px))


def depth_to_png16(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres to KITTI's uint16 encoding (x256, 0 = no depth)."""
    depth_m = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if depth_m.max(initial=0.0) > _UINT16_MAX_M:
        raise ValueError(
            f"Depth up to {depth_m.max():.1f} m does not fit a uint16 PNG at x{DEPTH_PNG_SCALE:g} "
            f"(max {_UINT16_MAX_M:.1f} m)."
        )
    return np.round(np.clip(depth_m, 0.0, None) * DEPTH_PNG_SCALE).astype(np.uint16)


def colour_scale(depth_m: np.ndarray) -> float:
    """The default top of the colour scale: the 99th percentile of the valid depth (1 m if none)."""
    depth_m = np.asarray(depth_m, np.float32)
    valid = np.isfinite(depth_m) & (depth_m > 0)
    return float(np.percentile(depth_m[valid], 99)) if valid.any() else 1.0


def colorize_depth(depth_m: np.ndarray, max_depth_m: float | None = None) -> np.ndarray:
    """A colour-mapped depth image with a legend bar in metres on its right.

    Near is bright, far is dark (magma, reversed). Pixels without depth
    (0, NaN, inf) are black.

    Args:
        depth_m: (h, w) depth in metres.
        max_depth_m: Top of the colour scale; default the 99th percentile.

    Returns:
        (h, w + legend, 3) uint8 BGR image, ready for `cv2.imwrite`.
    """
    depth_m = np.asarray(depth_m, np.float32)
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if max_depth_m is None:
        max_depth_m = colour_scale(depth_m)
    max_depth_m = max(float(max_depth_m), 1e-3)
    digits = 0 if max_depth_m >= 10 else 1
    colored = colorize_map(np.where(valid, depth_m, 0), 0.0, max_depth_m, cv2.COLORMAP_MAGMA, reverse=True,
                           label=lambda v: f"{v:.{digits}f} m")
    colored[:, : depth_m.shape[1]][~valid] = 0
    return colored


def colorize_map(values: np.ndarray, low: float, high: float, colormap: int = cv2.COLORMAP_VIRIDIS,
                 reverse: bool = False, label=lambda v: f"{v:.2f}") -> np.ndarray:
    """A colour-mapped (h, w) map with a legend bar of `low..high` on its right.

    Args:
        values: (h, w) values; those outside `low..high` take the end colours.
        low, high: The ends of the colour scale (`high > low`).
        colormap: An OpenCV colour map.
        reverse: Maps `low` to the colour map's top end instead of its bottom.
        label: Formats a legend tick value.

    Returns:
        (h, w + legend, 3) uint8 BGR image.
    """
    values = np.asarray(values, np.float32)
    span = max(float(high) - float(low), 1e-12)
    normalized = np.clip((np.nan_to_num(values, nan=low) - low) / span, 0, 1)
    if reverse:
        normalized = 1 - normalized
    colored = cv2.applyColorMap(np.uint8(np.round(normalized * 255)), colormap)
    return np.concatenate([colored, _legend(values.shape[0], low, high, colormap, reverse, label)], axis=1)


def _legend(height: int, low: float, high: float, colormap: int, reverse: bool, label, ticks: int = 5) -> np.ndarray:
    font_scale = max(0.35, min(1.0, height / 600))
    labels = [label(low + k / (ticks - 1) * (high - low)) for k in range(ticks)]
    text_w = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)[0][0] for t in labels)
    bar_w = max(12, height // 25)
    legend = np.full((height, bar_w + text_w + 16, 3), 255, np.uint8)
    # Top of the bar is `high`, bottom is `low`.
    ramp = np.linspace(1, 0, height, dtype=np.float32)[:, None].repeat(bar_w, axis=1)
    if reverse:
        ramp = 1 - ramp
    legend[:, 4 : 4 + bar_w] = cv2.applyColorMap(np.uint8(np.round(ramp * 255)), colormap)
    for k, text in enumerate(labels):
        y = int(round((1 - k / (ticks - 1)) * (height - 1)))
        (_, text_h), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)
        text_y = min(max(y + text_h // 2, text_h + 1), height - baseline - 1)
        cv2.line(legend, (4 + bar_w, y), (8 + bar_w, y), (0, 0, 0), 1)
        cv2.putText(
            legend, text, (10 + bar_w, text_y), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (0, 0, 0), 1, cv2.LINE_AA
        )
    return legend


def write_image(path: str, image: np.ndarray) -> None:
    """cv2.imwrite, atomically, raising on failure instead of returning False."""
    ext = os.path.splitext(path)[1] or ".png"
    ok, encoded = cv2.imencode(ext, image)
    if not ok:
        raise OSError(f"Could not encode an image of shape {image.shape} as {ext} for {path}")
    fileio.write_bytes(path, encoded.tobytes())


def write_depth_outputs(out_dir: str, stem: str, depth_m: np.ndarray, max_depth_m: float | None = None) -> dict:
    """Writes `<stem>_depth.npy` (metres), `<stem>_depth.png` (uint16 x256) and `<stem>_depth_color.png`.

    Returns:
        The three paths, by kind: `{"npy", "png16", "color"}`.
    """
    paths = {
        "npy": os.path.join(out_dir, f"{stem}_depth.npy"),
        "png16": os.path.join(out_dir, f"{stem}_depth.png"),
        "color": os.path.join(out_dir, f"{stem}_depth_color.png"),
    }
    fileio.write_npy(paths["npy"], depth_m.astype(np.float32))
    write_image(paths["png16"], depth_to_png16(depth_m))
    write_image(paths["color"], colorize_depth(depth_m, max_depth_m))
    return paths


def read_rgb(path: str) -> np.ndarray:
    """Reads an image file as (h, w, 3) uint8 RGB, naming the file if it cannot.

    The header is checked first (`banet_tf.data.image_header`): the format,
    the size against the pixel limit, the channels. Grey, grey + alpha,
    RGBA and 16-bit images are converted as OpenCV converts them to 8-bit
    colour (alpha dropped, 16 bits shifted to 8), and a JPEG's EXIF
    orientation is applied.
    """
    if not os.path.isfile(path):
        raise MissingFileError(f"Image not found: {path}")
    header = image_header(path)
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"Could not decode {path} as an image (unreadable, truncated or not an image file).")
    if image.shape[:2] not in ((header.height, header.width), (header.width, header.height)):
        raise InputError(f"{path}: decoded to {image.shape[1]} x {image.shape[0]} pixels where its header says "
                         f"{header.width} x {header.height} (a damaged file)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
