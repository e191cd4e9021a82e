"""One sample's files, as the dataset index checks them: from their headers, decoded, and measured.

The samples and what is found of them (`Sample`, `BadSample`, `SampleStats`),
and the checks of one sample's files (`inspect_sample`): the image's header
(`banet_tf.data.image_header`), the depth's and mask's PNG or `.npy` header,
their sizes against each other, and with full validation the decoded depth
(no NaN, inf or negative value; its density and range). `banet_tf.data.index`
runs them over a split and caches what they find.

numpy, cv2 and the standard library only: no TensorFlow.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile

import cv2
import numpy as np

from banet_tf.data.headers import ArrayFile, array_file, load_array, png_header
from banet_tf.data.image_header import check_size, image_header
from banet_tf.errors import BanetError, InputError

_DEPTH_DTYPES = ("float32", "float64")
_MASK_DTYPES = ("float32", "float64", "uint8", "bool")

class DatasetError(BanetError, ValueError):
    """A dataset on disk is missing, empty or has bad samples."""


class DatasetFileError(DatasetError):
    """A dataset's file that is there but malformed (a calibration, intrinsics, a CSV list): an error wherever
    it is read, never a split taken as absent."""


@dataclasses.dataclass(frozen=True)
class Sample:
    """One image with its ground truth.

    Args:
        name: Identifier, unique within a split (e.g. `<drive>/image_02/<frame>`).
        image: RGB image file (PNG or JPEG).
        depth: Depth file (16-bit PNG in metres x 256, `.npy` or `.npz`), or
            None for a test image.
        mask: Optional validity mask file (PNG, `.npy` or `.npz`; nonzero = valid).
        max_depth_m: Ground truth beyond this is invalid (DIODE: 50 m indoors,
            300 m outdoors).
        depth_array: For `.npy`/`.npz` depth: where its data lies.
        mask_array: Likewise for the mask.
        focal_px: The image's focal length fx in pixels, where the dataset
            records it (`banet_tf.data.camera`), else None.
    """

    name: str
    image: str
    depth: str | None
    mask: str | None = None
    max_depth_m: float = 80.0
    depth_array: ArrayFile | None = None
    mask_array: ArrayFile | None = None
    focal_px: float | None = None


@dataclasses.dataclass(frozen=True)
class BadSample:
    file: str
    reason: str


@dataclasses.dataclass
class SampleStats:
    """What full validation measures of one sample (for `banet_tf.data.check`)."""

    image_size: tuple[int, int]
    depth_size: tuple[int, int] | None = None
    density: float | None = None
    depth_min_m: float | None = None
    depth_max_m: float | None = None



def _image_size(path: str, full: bool) -> tuple[int, int]:
    """The image's size from its header (`image_header`: format, pixel limit, channels); `full` decodes it too."""
    try:
        header = image_header(path)
    except InputError as error:  # the sample's reason; the index names the file
        raise ValueError(str(error).removeprefix(f"{path}: ")) from None
    if full:
        image = cv2.imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is None:
            raise ValueError("cannot be decoded as an image (unreadable or corrupt)")
        if image.shape[:2] != (header.height, header.width):
            raise ValueError(f"decodes to {image.shape[1]} x {image.shape[0]} pixels where its header says "
                             f"{header.width} x {header.height}")
    return header.height, header.width


def _map_size(shape: tuple[int, ...], what: str) -> tuple[int, int]:
    if len(shape) == 2 or (len(shape) == 3 and shape[2] == 1):
        return shape[0], shape[1]
    raise ValueError(f"{what} array has shape {shape}; expected (h, w) or (h, w, 1)")


def read_depth(sample: Sample) -> np.ndarray:
    """Depth of a sample in metres, (h, w) float32, 0 = none (before masking). For tests and checks."""
    if sample.depth_array is not None:
        return load_array(sample.depth_array).astype(np.float32)
    return _decoded_png(sample.depth, png_header(sample.depth)[:2], "depth").astype(np.float32) / 256.0


def read_depth_file(path: str) -> np.ndarray:
    """A depth map file on its own (16-bit PNG, `.npy` or `.npz`), checked as the index checks it, in metres.

    Raises:
        DatasetFileError: naming the file, for any header, size, dtype or
            decoding problem.
    """
    try:
        size, array = _map_header(path, "depth")
        if array is not None:
            return load_array(array).astype(np.float32)
        return _decoded_png(path, size, "depth").astype(np.float32) / 256.0
    except (ValueError, OSError) as error:
        raise DatasetFileError(f"{path}: {str(error).removeprefix(f'{path}: ')}") from None


def _decoded_png(path: str, size: tuple[int, int], role: str) -> np.ndarray:
    """A depth or mask PNG decoded as it is stored, checked against the size its header gave."""
    depth = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise ValueError(f"{role} PNG cannot be decoded (corrupt data)")
    if depth.shape[:2] != size:
        raise ValueError(f"{role} PNG decodes to {depth.shape[1]}x{depth.shape[0]} where its header says "
                         f"{size[1]}x{size[0]}")
    return depth


def read_mask(sample: Sample) -> np.ndarray | None:
    if sample.mask is None:
        return None
    if sample.mask_array is not None:
        return load_array(sample.mask_array) != 0
    mask = _decoded_png(sample.mask, png_header(sample.mask)[:2], "mask")
    return (mask if mask.ndim == 2 else mask[..., 0]) != 0


def _map_file(path: str, role: str, image: str,
              image_size: tuple[int, int]) -> tuple[tuple[int, int], ArrayFile | None]:
    """The size of a depth or mask file, checked against its image's, and its array's location if `.npy`/`.npz`.

    `role` is `"depth"` (a PNG must be 16-bit grayscale, metres x 256) or
    `"mask"` (any PNG; nonzero is valid).
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{role} file missing: {path}")
    size, array = _map_header(path, role)
    if size != image_size:
        raise ValueError(f"{role} is {size[0]}x{size[1]} but its image {image} is {image_size[0]}x{image_size[1]}")
    return size, array


def _map_header(path: str, role: str) -> tuple[tuple[int, int], ArrayFile | None]:
    """A depth or mask file's size from its header, with the pixel limit, and its array's location if an array."""
    array = None
    if path.lower().endswith(".png"):
        height, width, bit_depth, colour_type = png_header(path)
        if role == "depth" and bit_depth != 16:
            raise ValueError(f"{bit_depth}-bit depth PNG; depth PNGs must be 16-bit (uint16, metres x 256)")
        if role == "depth" and colour_type != 0:
            raise ValueError(f"depth PNG has colour type {colour_type}; expected single-channel grayscale (0)")
        size = (height, width)
    elif path.lower().endswith((".npy", ".npz")):
        array = array_file(path)
        dtypes = _DEPTH_DTYPES if role == "depth" else _MASK_DTYPES
        if array.dtype not in dtypes:
            raise ValueError(f"{role} dtype {array.dtype}; expected one of {', '.join(dtypes)}")
        size = _map_size(array.shape, role)
    else:
        raise ValueError(f"unsupported {role} format; expected a {'16-bit ' * (role == 'depth')}.png, .npy or .npz")
    try:
        check_size(*size, path)
    except InputError as error:
        raise ValueError(str(error).removeprefix(f"{path}: ")) from None
    return size, array


def inspect_sample(sample: Sample, full: bool = True) -> tuple[Sample, SampleStats | None, BadSample | None]:
    """Validates one sample's files; returns it completed with array locations, or why it is bad.

    Always: the files exist and their headers agree (format, dtype, size).
    With `full`, the depth (and mask) are also decoded: no NaN, inf or
    negative depth, and the density and range of the valid pixels.
    """
    current = sample.image
    try:
        if not os.path.isfile(sample.image):
            raise FileNotFoundError(f"image file missing: {sample.image}")
        stats = SampleStats(image_size=_image_size(sample.image, full))
        if sample.depth is None:
            return sample, stats, None
        current = sample.depth
        stats.depth_size, depth_array = _map_file(sample.depth, "depth", sample.image, stats.image_size)
        mask_array = None
        if sample.mask is not None:
            current = sample.mask
            _, mask_array = _map_file(sample.mask, "mask", sample.image, stats.image_size)
        sample = dataclasses.replace(sample, depth_array=depth_array, mask_array=mask_array)
        if not full and depth_array is not None:  # a raw read: the values are checked without a decode
            current = sample.depth
            _check_depth_values(load_array(depth_array))
        if full:
            current = sample.depth
            valid, depth = _valid_depth(sample, stats.depth_size)
            if sample.mask is not None:
                current = sample.mask
                valid &= read_mask(sample)
            stats.density = float(valid.mean())
            if valid.any():
                stats.depth_min_m, stats.depth_max_m = float(depth[valid].min()), float(depth[valid].max())
        return sample, stats, None
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        return sample, None, BadSample(file=current, reason=str(error))


def _valid_depth(sample: Sample, depth_size: tuple[int, int]):
    """The decoded depth and its pixels with ground truth in (0, max depth]; ValueError for a corrupt map."""
    depth = read_depth(sample)
    if depth.shape != depth_size:
        raise ValueError("depth PNG cannot be decoded (corrupt data)")
    _check_depth_values(depth)
    return (depth > 0) & (depth <= sample.max_depth_m), depth


def _check_depth_values(depth: np.ndarray) -> None:
    finite = np.isfinite(depth)
    if not finite.all():
        raise ValueError(f"depth has {int((~finite).sum())} NaN/inf value(s)")
    if (depth < 0).any():
        raise ValueError(f"depth has {int((depth < 0).sum())} negative value(s) (min {depth.min():.3f} m)")
