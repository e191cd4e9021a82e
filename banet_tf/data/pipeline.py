"""The `tf.data` pipeline: index -> decode -> parse (train or eval) -> batches.

One builder feeds training, evaluation and int8 calibration. Only graph ops
run per sample (no `py_function`): PNGs decode with `tf.io.decode_png` (16-bit
depth as uint16), `.npy`/`.npz` arrays with `tf.io.decode_raw` at the data
offset the index found.

A file that the index's header checks passed but that cannot be decoded (a
PNG corrupt inside its data) stops the pipeline with TensorFlow's error,
which gives the file's size only; inside `naming_bad_files` the error names
the file (`explain_decode_error`).

Every element is a dict (after batching, each entry gains a leading batch axis):

- `"image"`: (H, W, 3) float32 RGB in [0, 255], the network input:
  half-sampled, then zero-padded at the bottom and right to `input_size`.
- `"depth"`: (H, W, 1) float32 ground truth in metres at network resolution,
  0 where invalid.
- `"mask"`: (H, W, 1) float32, 1 where `"depth"` is valid ground truth; the
  padding is 0.
- `"name"`: string, the sample's name in its index.

Evaluation elements also carry the full-resolution ground truth, because
metrics compare at ground-truth resolution:

- `"depth_full"`, `"mask_full"`: (downsample*H, downsample*W, 1), zero-padded.
- `"valid_size"`: int32 (2,), the size of the image inside `"image"`: crop
  the prediction to it before upsampling.
- `"full_size"`: int32 (2,), the size of the ground truth inside `"depth_full"`.

Half-sampling never mixes invalid zeros into valid depth: each low-resolution
depth is the mean of the valid pixels of its block, and valid where any is.

Reference: the paper's Section IV (augmentation: random horizontal flip and
colour jitter, KITTI's random 352x1216 crop; inputs half-sampled).
"""

from __future__ import annotations

import contextlib
import math
import os
import re

import cv2
import numpy as np
import tensorflow as tf

from banet_tf.config import DataConfig
from banet_tf.data import augment
from banet_tf.data.index import DatasetError, DatasetIndex, Sample

MODES = ("train", "eval", "calibration")
_DEPTH_KIND = {"png": 0, "float32": 1, "float64": 2}
_MASK_KIND = {None: -1, "png": 0, "float32": 1, "float64": 2, "uint8": 3, "bool": 3}


def _records(index: DatasetIndex) -> dict[str, np.ndarray]:
    def array_fields(sample: Sample, which: str):
        info = getattr(sample, f"{which}_array")
        path = getattr(sample, which)
        if path is None:
            return "", _MASK_KIND[None], 0, 0, 0
        if info is None:
            return path, 0, 0, 0, 0
        kind = (_DEPTH_KIND if which == "depth" else _MASK_KIND)[info.dtype]
        return info.path, kind, info.offset, info.shape[0], info.shape[1]

    fields = {k: [] for k in ("name", "image", "depth", "depth_kind", "depth_offset", "depth_h", "depth_w",
                              "mask", "mask_kind", "mask_offset", "mask_h", "mask_w", "max_depth_m")}
    for sample in index.samples:
        fields["name"].append(sample.name)
        fields["image"].append(sample.image)
        for which in ("depth", "mask"):
            path, kind, offset, h, w = array_fields(sample, which)
            fields[which].append(path)
            fields[f"{which}_kind"].append(kind)
            fields[f"{which}_offset"].append(offset)
            fields[f"{which}_h"].append(h)
            fields[f"{which}_w"].append(w)
        fields["max_depth_m"].append(sample.max_depth_m)
    out = {k: np.asarray(v) for k, v in fields.items()}
    for k in ("depth_kind", "depth_offset", "depth_h", "depth_w", "mask_kind", "mask_offset", "mask_h", "mask_w"):
        out[k] = out[k].astype(np.int64)
    out["max_depth_m"] = out["max_depth_m"].astype(np.float32)
    return out


def _raw_array(path, offset, h, w, dtype):
    itemsize = tf.dtypes.as_dtype(dtype).size
    data = tf.strings.substr(tf.io.read_file(path), offset, h * w * itemsize)
    return tf.reshape(tf.io.decode_raw(data, dtype, little_endian=True), tf.stack([h, w, 1]))


def decode(record):
    """Reads one indexed sample: uint8 RGB, float32 depth in metres and a boolean validity map."""
    image = tf.io.decode_image(tf.io.read_file(record["image"]), channels=3, expand_animations=False)
    image.set_shape([None, None, 3])
    out = {"name": record["name"], "image": image}
    if record.get("has_depth", True) is False:
        return out

    def png_depth():
        png = tf.io.decode_png(tf.io.read_file(record["depth"]), channels=1, dtype=tf.uint16)
        return tf.cast(png, tf.float32) / 256.0

    def npy_depth(dtype):
        return lambda: tf.cast(_raw_array(record["depth"], record["depth_offset"], record["depth_h"],
                                          record["depth_w"], dtype), tf.float32)

    depth = tf.switch_case(tf.cast(record["depth_kind"], tf.int32),
                           [png_depth, npy_depth(tf.float32), npy_depth(tf.float64)])
    depth.set_shape([None, None, 1])

    def no_mask():
        return tf.fill(tf.shape(depth), True)

    def png_mask():
        # uint16 keeps a 16-bit mask's small values nonzero; 8-bit PNGs are scaled up.
        return tf.io.decode_png(tf.io.read_file(record["mask"]), channels=1, dtype=tf.uint16) > 0

    def npy_mask(dtype):
        return lambda: _raw_array(record["mask"], record["mask_offset"], record["mask_h"], record["mask_w"], dtype) > 0

    mask = tf.switch_case(tf.cast(record["mask_kind"] + 1, tf.int32),
                          [no_mask, png_mask, npy_mask(tf.float32), npy_mask(tf.float64), npy_mask(tf.uint8)])
    mask.set_shape([None, None, 1])
    # NaN fails both comparisons, and the bound is finite, so +-inf fails one: no separate finiteness test.
    max_depth = tf.minimum(record["max_depth_m"], np.finfo(np.float32).max)
    valid = mask & (depth > 0) & (depth <= max_depth)
    out["depth"] = tf.where(valid, depth, 0.0)
    out["valid"] = valid
    return out


def parse(sample, config: DataConfig, training: bool, seed=None):
    """The train or eval path from a decoded sample to the dict the module docstring describes."""
    image, depth, valid = sample["image"], sample["depth"], sample["valid"]
    if config.crop_size is not None:
        crop = tf.constant(config.crop_size, tf.int32)
        offset = augment.crop_offsets(tf.shape(image)[:2], crop, seed, training)

        def box(x):
            x = x[offset[0] : offset[0] + crop[0], offset[1] : offset[1] + crop[1]]
            return tf.ensure_shape(x, [*config.crop_size, x.shape[-1]])

        image, depth, valid = box(image), box(depth), box(valid)
    full_depth, full_valid = depth, valid
    image, depth, valid = augment.downsample(image, depth, valid, config.downsample)
    if training:
        # Flip and jitter after half-sampling: the same result on a quarter of the pixels
        # (both commute with block averaging, up to the non-linearity of hue and saturation).
        seeds = tf.random.experimental.stateless_split(seed, 2)
        if config.flip:
            flip = tf.random.stateless_uniform([], seeds[0]) < 0.5
            image, depth, valid = (tf.cond(flip, lambda x=x: tf.reverse(x, [1]), lambda x=x: x)
                                   for x in (image, depth, valid))
        image = augment.color_jitter(image, config, seeds[1])

    height, width = config.input_size
    valid_size = tf.shape(image)[:2]
    tf.debugging.assert_less_equal(
        valid_size, tf.constant([height, width]),
        message=f"a half-sampled sample is larger than input_size={config.input_size}")
    pad = lambda x, h, w: tf.image.pad_to_bounding_box(x, 0, 0, h, w)  # noqa: E731
    out = {
        "name": sample["name"],
        "image": tf.ensure_shape(pad(image, height, width), [height, width, 3]),
        "depth": tf.ensure_shape(pad(depth, height, width), [height, width, 1]),
        "mask": tf.ensure_shape(pad(tf.cast(valid, tf.float32), height, width), [height, width, 1]),
    }
    if not training:
        full_h, full_w = height * config.downsample, width * config.downsample
        out["depth_full"] = tf.ensure_shape(pad(full_depth, full_h, full_w), [full_h, full_w, 1])
        out["mask_full"] = tf.ensure_shape(pad(tf.cast(full_valid, tf.float32), full_h, full_w), [full_h, full_w, 1])
        out["valid_size"] = valid_size
        out["full_size"] = tf.shape(full_depth)[:2]
    return out


def check_sizes(index: DatasetIndex, config: DataConfig) -> None:
    """Fails before any step when a sample cannot be cropped or does not fit `input_size`."""
    height, width = config.input_size
    for sample, stats in zip(index.samples, index.stats, strict=True):
        h, w = stats.image_size
        if config.crop_size is not None:
            if h < config.crop_size[0] or w < config.crop_size[1]:
                raise DatasetError(
                    f"{sample.image} is {h}x{w}, smaller than crop_size={config.crop_size}; lower the crop size "
                    "or pass crop_size=None")
            h, w = config.crop_size
        small = (math.ceil(h / config.downsample), math.ceil(w / config.downsample))
        if small[0] > height or small[1] > width:
            raise DatasetError(
                f"{sample.image} is {stats.image_size[0]}x{stats.image_size[1]}: after "
                f"{'cropping to ' + str(config.crop_size) + ' and ' if config.crop_size else ''}"
                f"half-sampling it is {small[0]}x{small[1]}, larger than input_size={config.input_size}. "
                f"Use input_size of at least ({math.ceil(small[0] / 32) * 32}, {math.ceil(small[1] / 32) * 32}) "
                "or a crop_size.")


def _map(ds: tf.data.Dataset, fn, **kwargs) -> tf.data.Dataset:
    """`ds.map(fn)`, without autograph.

    The pipeline's functions branch in Python on the config alone, and on
    tensors only through `tf.cond` and `tf.switch_case`: autograph has nothing
    to convert in them, and took seconds per new pipeline to find that out.
    """
    return ds.map(tf.autograph.experimental.do_not_convert(fn), **kwargs)


def _parsed(ds: tf.data.Dataset, config: DataConfig, mode: str, has_depth: bool, epoch: int) -> tf.data.Dataset:
    """Decoded samples to network inputs: augmented in training, images only for calibration."""
    if mode == "calibration" and not has_depth:
        def parse_image(sample):
            dummy = tf.zeros_like(sample["image"][..., :1], tf.float32)
            parsed = parse({**sample, "depth": dummy, "valid": dummy > 0}, config, training=False)
            return {"name": parsed["name"], "image": parsed["image"]}
        ds = _map(ds, parse_image, num_parallel_calls=tf.data.AUTOTUNE)
    elif mode == "train":
        # Each element gets its own augmentation seed from a running counter,
        # so a run is reproducible whatever the parallelism.
        seeds = _map(tf.data.Dataset.counter(start=epoch << 32),
                     lambda i: tf.stack([tf.cast(config.seed, tf.int64), i]))
        ds = _map(tf.data.Dataset.zip(ds, seeds), lambda s, seed: parse(s, config, training=True, seed=seed),
                  num_parallel_calls=tf.data.AUTOTUNE)
    else:
        ds = _map(ds, lambda s: parse(s, config, training=False), num_parallel_calls=tf.data.AUTOTUNE)
        if mode == "calibration":
            ds = _map(ds, lambda s: {"name": s["name"], "image": s["image"]})
    return ds


# TensorFlow's decoders name the data's size, not its file.
_DECODE_ERROR = re.compile(r"Invalid (?:PNG|JPEG) data(?: or crop window)?, (?:data )?size (\d+)")


def explain_decode_error(error: Exception, *indexes: DatasetIndex) -> DatasetError | None:
    """The error of a file that a pipeline could not decode, naming it; None for another error.

    The decoder's message gives the size of the bad file: the indexes' image,
    depth and mask files of that size are decoded with cv2 to find it.
    """
    match = _DECODE_ERROR.search(str(error))
    if match is None:
        return None
    size = int(match.group(1))
    for index in indexes:
        for sample in index.samples:
            for path in (sample.image, sample.depth, sample.mask):
                if not path or not path.lower().endswith((".png", ".jpg", ".jpeg")):
                    continue
                try:
                    if os.path.getsize(path) != size:
                        continue
                except OSError:
                    continue
                if cv2.imread(path, cv2.IMREAD_UNCHANGED) is None:
                    return DatasetError(
                        f"{index.dataset} {index.split}: bad sample {path}: cannot be decoded (corrupt data; its "
                        "header and trailer are whole); `python -m banet_tf.data.check` decodes every file")
    names = ", ".join(f"{index.dataset} {index.split}" for index in indexes)
    return DatasetError(f"{names}: a file of {size} bytes cannot be decoded ({match.group(0)}), and no indexed file "
                        "of that size fails to decode now; `python -m banet_tf.data.check` decodes every file")


@contextlib.contextmanager
def naming_bad_files(*indexes: DatasetIndex):
    """Iterating pipelines of these indexes inside: a file that cannot be decoded raises `DatasetError` naming it.

    Also where the decoder's error reaches here inside another one: the int8
    converter reads its calibration images itself, and its error quotes the
    decoder's message (`deploy.export.ExportError`).
    """
    try:
        yield
    except (tf.errors.InvalidArgumentError, RuntimeError) as error:
        explained = explain_decode_error(error, *indexes)
        if explained is None:
            raise
        raise explained from error


def build_dataset(index: DatasetIndex, config: DataConfig, mode: str = "train", batch_size: int = 1,
                  repeat: int | None = 1, drop_remainder: bool | None = None, epoch: int = 0) -> tf.data.Dataset:
    """Builds the batched pipeline of one split.

    Args:
        index: The split's index (`banet_tf.data.registry.index_dataset`).
        config: Augmentation, sizes, caching and determinism.
        mode: `"train"` (shuffled, augmented), `"eval"` (in index order, with
            full-resolution ground truth) or `"calibration"` (eval path,
            images only: int8 calibration).
        batch_size: Samples per batch.
        repeat: Epochs to yield (None: forever). Each epoch is reshuffled,
            deterministically from `config.seed`.
        drop_remainder: Default True in training, False otherwise.
        epoch: The first epoch's number. Order and augmentation depend only
            on `(config.seed, epoch)`, so a resumed run rebuilds the same
            stream from its epoch.

    Returns:
        A `tf.data.Dataset` of dicts (see the module docstring).
    """
    if mode not in MODES:
        raise ValueError(f"Unknown mode {mode!r}. Valid modes: {', '.join(MODES)}.")
    if mode != "calibration" and any(s.depth is None for s in index.samples):
        raise DatasetError(f"{index.dataset} {index.split} has no ground truth: only mode='calibration' can read it")
    check_sizes(index, config)
    training = mode == "train"
    options = tf.data.Options()
    options.deterministic = config.deterministic
    records = tf.data.Dataset.from_tensor_slices(_records(index))
    has_depth = all(s.depth is not None for s in index.samples)

    def decode_record(record):
        if not has_depth:
            record = {**record, "has_depth": False}
        return decode(record)

    if config.cache:
        ds = _map(records, decode_record, num_parallel_calls=tf.data.AUTOTUNE).cache()
    else:
        ds = records
    if training:
        ds = ds.shuffle(config.shuffle_buffer or len(index), seed=config.seed * 1_000_003 + epoch,
                        reshuffle_each_iteration=True)
    ds = ds.repeat(repeat) if repeat != 1 else ds
    if not config.cache:
        ds = _map(ds, decode_record, num_parallel_calls=tf.data.AUTOTUNE)
    ds = _parsed(ds, config, mode, has_depth, epoch)
    if drop_remainder is None:
        drop_remainder = training
    return ds.batch(batch_size, drop_remainder=drop_remainder).prefetch(tf.data.AUTOTUNE).with_options(options)
