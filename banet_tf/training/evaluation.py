"""Evaluation at ground-truth resolution, as the KITTI devkit does it.

The prediction is cropped of its padding (to the batch's `"valid_size"`),
bilinearly upsampled to the ground truth's size (`"full_size"`) and compared
with the full-resolution ground truth, per image; the metrics are then
averaged over images (`banet_tf.metrics`).
"""

from __future__ import annotations

import time

import numpy as np
import tensorflow as tf

from banet_tf.config import DataConfig
from banet_tf.data.index import DatasetError, DatasetIndex, read_depth, read_mask
from banet_tf.metrics import MetricAccumulator, depth_metrics_tf


def upsample_to_ground_truth(pred, valid_size, full_size, full_shape):
    """Crops each prediction to its valid size and resizes it bilinearly to its ground truth.

    Args:
        pred: (B, H, W, 1) predictions at network resolution.
        valid_size, full_size: (B, 2) int32 from the eval batch.
        full_shape: Static `(H_full, W_full)` of the padded ground truth.

    Returns:
        (B, H_full, W_full, 1), zero outside each image's `full_size`.
    """

    def one(args):
        p, v, f = args
        crop = p[: v[0], : v[1]]
        resized = tf.image.resize(crop[None], f, method="bilinear")[0]
        return tf.image.pad_to_bounding_box(resized, 0, 0, full_shape[0], full_shape[1])

    return tf.map_fn(one, (pred, valid_size, full_size), fn_output_signature=tf.TensorSpec(
        [full_shape[0], full_shape[1], 1], tf.float32))


def score_predictions(pred, batch):
    """Per-image metrics of (B, H, W, 1) network-resolution predictions against an eval batch's ground truth."""
    full_shape = batch["depth_full"].shape[1:3]
    full = upsample_to_ground_truth(pred, batch["valid_size"], batch["full_size"], full_shape)
    return depth_metrics_tf(full, batch["depth_full"], batch["mask_full"])


def evaluate_predictions(predict, dataset, progress=None) -> dict:
    """The nine metrics of any predictor, scored exactly as `evaluate` scores a Keras model.

    Args:
        predict: Maps one (H, W, 3) float32 network input to (H, W) metres
            (for example `banet_tf.runtime.litert.DepthModel.predict`).
        dataset: `build_dataset(..., mode="eval")`.

    Returns:
        `{"metrics", "images", "ms_per_image"}` (the time of `predict` alone).
    """
    score = tf.function(score_predictions, reduce_retracing=True, autograph=False)
    ours, seconds = MetricAccumulator(), 0.0
    for i, batch in enumerate(dataset):
        start = time.perf_counter()
        pred = np.stack([predict(image) for image in batch["image"].numpy()])[..., None]
        seconds += time.perf_counter() - start
        metrics, has_pixels = score(tf.constant(pred, tf.float32), batch)
        ours.update({k: v.numpy() for k, v in metrics.items()}, has_pixels.numpy())
        if progress is not None:
            progress.update(i + 1)
    return {"metrics": ours.result(), "images": ours.images,
            "ms_per_image": 1000.0 * seconds / ours.images if ours.images else None}


def make_eval_step(model, with_baseline: bool = True):
    """A compiled step: predictions at ground-truth resolution and their per-image metrics.

    With `with_baseline`, also the metrics of a constant prediction (the step's
    `baseline_m`); without, the step returns None in their place.
    """

    @tf.function(reduce_retracing=True, autograph=False)
    def step(batch, baseline_m):
        pred = tf.cast(model(batch["image"], training=False), tf.float32)
        metrics, has_pixels = score_predictions(pred, batch)
        if not with_baseline:
            return metrics, None, has_pixels
        constant = tf.fill(tf.shape(batch["depth_full"]), tf.cast(baseline_m, tf.float32))
        baseline, _ = depth_metrics_tf(constant, batch["depth_full"], batch["mask_full"])
        return metrics, baseline, has_pixels

    step.with_baseline = with_baseline
    return step


def evaluate(model, dataset, baseline_m: float | None = None, progress=None, step=None) -> dict:
    """The nine metrics of `model` (and of a constant prediction) on an eval dataset.

    Args:
        model: A depth model, images in [0, 255] to metres.
        dataset: `build_dataset(..., mode="eval")`.
        baseline_m: Depth of the constant baseline (the training median);
            None to skip it.
        progress: Optional `keras.utils.Progbar`-like object with `update(n)`.
        step: `make_eval_step(model, with_baseline=baseline_m is not None)`,
            to reuse across calls (its graph is traced once, on its first
            call); None makes one for this call.

    Returns:
        `{"metrics", "baseline" (or None), "images", "ms_per_image"}`.
    """
    wanted = baseline_m is not None
    if step is None:
        step = make_eval_step(model, with_baseline=wanted)
    elif (made := getattr(step, "with_baseline", None)) != wanted:
        raise ValueError(f"evaluate: a step made with with_baseline={made} cannot score baseline_m={baseline_m}; "
                         f"make it with with_baseline={wanted}")
    ours, constant = MetricAccumulator(), MetricAccumulator()
    seconds, timed_images = 0.0, 0
    for i, batch in enumerate(dataset):
        start = time.perf_counter()
        metrics, baseline, has_pixels = step(batch, tf.constant(baseline_m or 1.0, tf.float32))
        metrics = {k: v.numpy() for k, v in metrics.items()}
        if i:  # the first call may trace
            seconds += time.perf_counter() - start
            timed_images += int(has_pixels.shape[0])
        ours.update(metrics, has_pixels.numpy())
        if baseline is not None:
            constant.update({k: v.numpy() for k, v in baseline.items()}, has_pixels.numpy())
        if progress is not None:
            progress.update(i + 1)
    return {
        "metrics": ours.result(),
        "baseline": constant.result() if baseline_m is not None else None,
        "images": ours.images,
        "ms_per_image": 1000.0 * seconds / timed_images if timed_images else None,
    }


def _read(reader, sample, path: str, index: DatasetIndex):
    try:
        return reader(sample)
    except ValueError as error:
        raise DatasetError(f"{index.dataset} {index.split}: bad sample {path}: {error}") from None


def median_depth(index: DatasetIndex, max_samples: int = 500, seed: int = 0) -> float:
    """Median of the valid ground truth over (a fixed random subset of) a training split."""
    rng = np.random.default_rng(seed)
    samples = index.samples
    if len(samples) > max_samples:
        samples = [samples[i] for i in sorted(rng.choice(len(samples), max_samples, replace=False))]
    values = []
    for sample in samples:
        # Files that the index's header checks passed, and that may still be corrupt inside.
        depth = _read(read_depth, sample, sample.depth, index)
        mask = _read(read_mask, sample, sample.mask, index)
        valid = np.isfinite(depth) & (depth > 0) & (depth <= sample.max_depth_m)
        if mask is not None:
            valid &= mask
        values.append(depth[valid])
    values = np.concatenate(values)
    if not values.size:
        raise ValueError(f"{index.dataset} {index.split} has no valid ground truth to take a median of")
    return float(np.median(values))


# The frame a dataset's samples are evaluated at, before half-sampling: KITTI's crop, DIODE's full frame.
EVALUATED_FRAME = {"kitti": (352, 1216), "diode": (768, 1024)}


def default_eval_split(dataset: str) -> str:
    """The split the paper reports: KITTI's 1000-image `val_selection`, else `val`."""
    return "val_selection" if dataset == "kitti" else "val"


def data_config_for_model(model, dataset: str, data_root: str, scene_type: str = "all",
                          downsample: int | None = None):
    """The `DataConfig` that evaluating a bare `.keras` model on `dataset` implies.

    The input size and the depth range are the model's own; the downsampling factor, unless
    given, is the smallest that fits the dataset's frame into the input
    (2 where the frame size is unknown, as for CSV data).
    """
    size = model.input_size
    if downsample is None:
        frame = EVALUATED_FRAME.get(dataset)
        downsample = 2 if frame is None else max(1, *(-(-side // s) for side, s in zip(frame, size, strict=True)))
    return DataConfig(dataset=dataset, data_root=data_root, scene_type=scene_type, input_size=size,
                      crop_size=EVALUATED_FRAME["kitti"] if dataset == "kitti" else None, downsample=downsample,
                      max_depth_m=model.max_depth_m)
