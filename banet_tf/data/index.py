"""The index of a dataset: which files make up each sample, checked before training.

Building an index finds the files, pairs each image with its depth (and
mask), and validates every file, so that a bad download fails at once with the
file and the reason, not hours into training. A pipeline is then built from
the index (`banet_tf.data.pipeline`).

Two levels of validation:

- `"headers"` reads what identifies a file: the PNG header and trailer
  (size, bit depth, truncation) and the `.npy` header (dtype, shape, size),
  and the values of a `.npy`/`.npz` depth array (NaN, inf, negative), which
  are a raw read with no decoding. It catches missing counterparts,
  truncated PNGs, 8-bit depth PNGs, size mismatches, pickled arrays and bad
  depth arrays while reading a few hundred bytes per PNG. This is the default
  for training, evaluation and export: an 86,000-sample KITTI split is
  checked in seconds. What it cannot see, a PNG corrupt inside its data,
  stops the input pipeline (`banet_tf.data.pipeline`).
- `"full"` also decodes every file and measures the depth (density, range),
  as `python -m banet_tf.data.check` does.

Either way the result is cached per file (`banet_tf.data.index_cache`): a
second look re-checks only the files whose size or mtime changed.

numpy, cv2 and the standard library only: no TensorFlow.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import sys
import time
import zipfile

import cv2
import numpy as np

from banet_tf import fileio
from banet_tf.data import index_cache
from banet_tf.data.headers import ArrayFile, array_file, load_array, png_header
from banet_tf.data.image_header import check_size, image_header
from banet_tf.errors import BanetError, InputError

VALIDATION_LEVELS = ("full", "headers")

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


@dataclasses.dataclass
class DatasetIndex:
    """The validated samples of one split, and the bad ones that were skipped."""

    dataset: str
    split: str
    root: str
    samples: list[Sample]
    bad: list[BadSample] = dataclasses.field(default_factory=list)
    stats: list[SampleStats] = dataclasses.field(default_factory=list)

    def __len__(self):
        return len(self.samples)

    def describe(self) -> str:
        text = f"{self.dataset} {self.split}: {len(self.samples)} samples under {self.root}"
        if self.bad:
            text += f", {len(self.bad)} bad sample(s) skipped"
        return text

    def head(self, n: int | None) -> DatasetIndex:
        """The first `n` samples (all of them when `n` is None or covers the split)."""
        if n is None or n >= len(self.samples):
            return self
        if n < 1:
            raise ValueError(f"cannot keep {n} samples of {self.dataset} {self.split}: give a positive count")
        return dataclasses.replace(self, samples=self.samples[:n], stats=self.stats[:n])

    def write_bad_list(self, path: str) -> None:
        """Writes the skipped samples as JSON lines of `{"file", "reason"}`, atomically."""
        fileio.write_text(path, "".join(json.dumps(dataclasses.asdict(b)) + "\n" for b in self.bad))


# --- File inspection -------------------------------------------------------------------------------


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


class Progress:
    """Prints `label: done/total (pct) ETA` to stderr at most every `interval_s` seconds."""

    def __init__(self, label: str, total: int, interval_s: float = 2.0, stream=None):
        self.label, self.total, self.interval_s = label, total, interval_s
        self.stream = stream or sys.stderr
        self.start = self.last = time.perf_counter()
        self.done = 0

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.perf_counter()
        if now - self.last >= self.interval_s or self.done == self.total:
            self.last = now
            elapsed = now - self.start
            eta = elapsed / max(self.done, 1) * (self.total - self.done)
            pct = 100.0 * self.done / max(self.total, 1)
            print(f"\r{self.label}: {self.done}/{self.total} ({pct:.0f}%), ETA {eta:.0f} s",
                  end="\n" if self.done == self.total else "", file=self.stream, flush=True)


def _from_cache(candidate: Sample, entry: dict):
    """The cached validation result of an unchanged sample."""
    if entry["bad"] is not None:
        return candidate, None, BadSample(**entry["bad"])
    arrays = {}
    for field in ("depth_array", "mask_array"):
        value = entry["arrays"][field]
        arrays[field] = None if value is None else ArrayFile(**{**value, "shape": tuple(value["shape"])})
    stats = entry["stats"]
    for field in ("image_size", "depth_size"):
        if stats[field] is not None:
            stats = {**stats, field: tuple(stats[field])}
    return dataclasses.replace(candidate, **arrays), SampleStats(**stats), None


def _cache_entry(identity: list, files: list, result) -> dict:
    sample, stats, problem = result
    return {"candidate": identity, "files": files, "bad": index_cache.as_json(problem),
            "stats": index_cache.as_json(stats),
            "arrays": None if problem else {"depth_array": index_cache.as_json(sample.depth_array),
                                            "mask_array": index_cache.as_json(sample.mask_array)}}


def validate(dataset: str, split: str, root: str, candidates: list[Sample], missing: list[BadSample],
             level: str = "headers", skip_bad: bool = False, workers: int | None = None,
             progress: bool = True, cache: bool = True, write_cache: bool = True) -> DatasetIndex:
    """Validates candidate samples and builds the index.

    Args:
        dataset, split, root: What is indexed, for messages.
        candidates: Samples whose files were found by the layout's rules.
        missing: Samples already known to be bad (e.g. a missing counterpart).
        level: `"headers"` or `"full"` (see the module docstring).
        skip_bad: Leave bad samples out (they are listed in `index.bad`)
            instead of raising.
        cache: Take unchanged samples from the index cache
            (`banet_tf.data.index_cache`; also off with `BANET_INDEX_CACHE=0`).
        write_cache: Write the cache back when something changed (False on
            the workers of a multi-worker run but its chief).

    Raises:
        DatasetError: a bad sample when `skip_bad` is False (naming its file
            and the reason, and how many others are bad), or no samples at all.
    """
    if level not in VALIDATION_LEVELS:
        raise ValueError(f"Unknown validation level {level!r}. Valid levels: {', '.join(VALIDATION_LEVELS)}.")
    workers = workers or min(8, 2 * (os.cpu_count() or 1))
    full = level == "full"
    use_cache = cache and index_cache.enabled()
    key = {"dataset": dataset, "split": split, "root": os.path.abspath(root), "level": level}
    cache_file = index_cache.cache_path(key) if use_cache else None
    cached, written_ns = index_cache.load(cache_file, key) if use_cache else ({}, 0)
    # Each candidate's identity and files' (size, mtime) are taken before any check, so that a file
    # changed while it is read is checked again next time.
    identities = [[c.image, c.depth, c.mask, c.max_depth_m, c.focal_px] for c in candidates]
    files = [index_cache.signature((c.image, c.depth, c.mask)) if use_cache else None for c in candidates]
    results: list = [None] * len(candidates)
    todo = []
    for i, candidate in enumerate(candidates):
        entry = cached.get(candidate.name)
        if files[i] is not None and entry is not None and entry.get("files") == files[i] \
                and entry.get("candidate") == identities[i] and index_cache.trusted(files[i], written_ns):
            try:
                results[i] = _from_cache(candidate, entry)
                continue
            except (KeyError, TypeError, AttributeError):  # a malformed entry: checked again
                pass
        todo.append(i)
    tracker = Progress(f"validating {dataset} {split}", len(todo)) if progress and len(todo) > 200 else None
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        for i, result in zip(todo, pool.map(lambda i: inspect_sample(candidates[i], full), todo), strict=True):
            results[i] = result
            if tracker:
                tracker.update()
    if use_cache and write_cache and (todo or len(cached) != len(candidates)):
        entries = {c.name: _cache_entry(identities[i], files[i], results[i])
                   for i, c in enumerate(candidates) if files[i] is not None}
        try:
            index_cache.save(cache_file, key, entries)
        except OSError as error:
            print(f"warning: cannot write the index cache {cache_file}: {error}", file=sys.stderr, flush=True)
    return _index_of(dataset, split, root, results, missing, skip_bad)


def _index_of(dataset: str, split: str, root: str, results: list, missing: list[BadSample],
              skip_bad: bool) -> DatasetIndex:
    """The index of the checked samples' `(sample, stats, problem)`; a DatasetError for a bad one (unless
    `skip_bad`) or for no usable sample."""
    samples, stats, bad = [], [], list(missing)
    for sample, sample_stats, problem in results:
        if problem is None:
            samples.append(sample)
            stats.append(sample_stats)
        else:
            bad.append(problem)
    bad.sort(key=lambda b: b.file)
    if bad and not skip_bad:
        first = bad[0]
        others = f" ({len(bad) - 1} more bad sample(s); pass --skip-bad to skip and list them)" if len(bad) > 1 else (
            " (pass --skip-bad to skip and list it)")
        raise DatasetError(f"{dataset} {split}: bad sample {first.file}: {first.reason}{others}")
    if not samples:
        raise DatasetError(f"{dataset} {split}: no usable samples under {root}" + (
            f" ({len(bad)} bad)" if bad else ""))
    return DatasetIndex(dataset=dataset, split=split, root=root, samples=samples, bad=bad, stats=stats)


def require_folder(path: str, dataset: str, what: str) -> None:
    """Fails with a message that says what the folder should hold."""
    if not os.path.isdir(path):
        raise DatasetError(f"{dataset}: folder not found: {path} (expected {what})")
