"""The KITTI depth-prediction devkit's metrics, in numpy and in TensorFlow.

Each metric is computed per image over its valid ground-truth pixels
(gt > 0, and the mask where given), then averaged over images. With
`e = pred - gt` and `d = ln(pred) - ln(gt)`:

=======  ==================================================  =======
name     definition                                          unit
=======  ==================================================  =======
silog    100 * sqrt(mean(d^2) - mean(d)^2)                   -
sqrel    100 * mean((e / gt)^2)  (KITTI's: divided by gt^2)  %
absrel   100 * mean(|e| / gt)                                 %
mae      mean(|e|)                                            m
rmse     sqrt(mean(e^2))                                      m
irmse    1000 * sqrt(mean((1/gt - 1/pred)^2))                 1/km
d25      100 * mean(max(pred/gt, gt/pred) < 1.25)             %
d56      ... < 1.25^2                                         %
d95      ... < 1.25^3                                         %
=======  ==================================================  =======

Predictions are clamped to at least `MIN_PREDICTION_M` so that the logs and
inverses stay finite. The numpy version is the reference; the TensorFlow
version computes the same per image, for whole batches in the graph.

Reference: Uhrig et al., "Sparsity Invariant CNNs", 3DV 2017 (the devkit);
the BANet paper's Table IV reports these nine.

Only `depth_metrics_tf` imports TensorFlow, inside it: the numpy metrics serve the TensorFlow-free runtime.
"""

from __future__ import annotations

import numpy as np

METRIC_NAMES = ("silog", "sqrel", "absrel", "mae", "rmse", "irmse", "d25", "d56", "d95")
MIN_PREDICTION_M = 1e-3


def compute_depth_metrics(pred, gt, mask=None) -> dict[str, float]:
    """The nine metrics of one image.

    Args:
        pred: Predicted depth in metres, any shape.
        gt: Ground-truth depth in metres, same shape; 0 = no ground truth.
        mask: Optional boolean array, same shape; False pixels are ignored.

    Returns:
        `{name: value}` for `METRIC_NAMES`.

    Raises:
        ValueError: shapes differ or the image has no valid pixel.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape or (mask is not None and np.shape(mask) != gt.shape):
        raise ValueError(
            f"pred, gt and mask must have one shape. Received: {pred.shape}, {gt.shape}"
            + ("" if mask is None else f", {np.shape(mask)}")
        )
    valid = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        valid &= np.asarray(mask, bool)
    if not valid.any():
        raise ValueError("the image has no valid ground-truth pixel")
    p = np.maximum(pred[valid], MIN_PREDICTION_M)
    g = gt[valid]
    e = p - g
    d = np.log(p) - np.log(g)
    ratio = np.maximum(p / g, g / p)
    return {
        "silog": float(100.0 * np.sqrt(max(np.mean(d**2) - np.mean(d) ** 2, 0.0))),
        "sqrel": float(100.0 * np.mean((e / g) ** 2)),
        "absrel": float(100.0 * np.mean(np.abs(e) / g)),
        "mae": float(np.mean(np.abs(e))),
        "rmse": float(np.sqrt(np.mean(e**2))),
        "irmse": float(1000.0 * np.sqrt(np.mean((1.0 / g - 1.0 / p) ** 2))),
        "d25": float(100.0 * np.mean(ratio < 1.25)),
        "d56": float(100.0 * np.mean(ratio < 1.25**2)),
        "d95": float(100.0 * np.mean(ratio < 1.25**3)),
    }


def average_metrics(per_image: list[dict[str, float]]) -> dict[str, float]:
    """The devkit's aggregate: the mean of each metric over images."""
    if not per_image:
        raise ValueError("no images to average")
    return {name: float(np.mean([m[name] for m in per_image])) for name in METRIC_NAMES}


def depth_metrics_tf(pred, gt, mask=None):
    """The nine metrics of each image of a batch, in the graph.

    Args:
        pred, gt: (B, H, W, 1) or (B, H, W) float tensors in metres.
        mask: Optional tensor of the same shape, nonzero = valid.

    Returns:
        `({name: (B,) float32}, (B,) bool)`: the per-image metrics, and which
        images had any valid pixel (the others' metrics are NaN).
    """
    import tensorflow as tf

    pred = tf.cast(pred, tf.float64)
    gt = tf.cast(gt, tf.float64)
    valid = tf.math.is_finite(gt) & (gt > 0)
    if mask is not None:
        valid &= tf.cast(mask, tf.bool)
    gt = tf.where(valid, gt, 1.0)
    p = tf.where(valid, tf.maximum(pred, MIN_PREDICTION_M), 1.0)
    weight = tf.cast(valid, tf.float64)
    axes = list(range(1, len(pred.shape)))
    count = tf.reduce_sum(weight, axes)
    has_pixels = count > 0

    def mean(x):
        return tf.reduce_sum(x * weight, axes) / tf.maximum(count, 1.0)

    e = p - gt
    d = tf.math.log(p) - tf.math.log(gt)
    ratio = tf.maximum(p / gt, gt / p)
    values = {
        "silog": 100.0 * tf.sqrt(tf.maximum(mean(d**2) - mean(d) ** 2, 0.0)),
        "sqrel": 100.0 * mean((e / gt) ** 2),
        "absrel": 100.0 * mean(tf.abs(e) / gt),
        "mae": mean(tf.abs(e)),
        "rmse": tf.sqrt(mean(e**2)),
        "irmse": 1000.0 * tf.sqrt(mean((1.0 / gt - 1.0 / p) ** 2)),
        "d25": 100.0 * mean(tf.cast(ratio < 1.25, tf.float64)),
        "d56": 100.0 * mean(tf.cast(ratio < 1.25**2, tf.float64)),
        "d95": 100.0 * mean(tf.cast(ratio < 1.25**3, tf.float64)),
    }
    nan = tf.constant(np.nan, tf.float64)
    return {k: tf.cast(tf.where(has_pixels, v, nan), tf.float32) for k, v in values.items()}, has_pixels


class MetricAccumulator:
    """Collects per-image metrics batch by batch and averages them over images."""

    def __init__(self):
        self.values = {name: [] for name in METRIC_NAMES}

    def update(self, per_image: dict, has_pixels) -> None:
        keep = np.asarray(has_pixels, bool)
        for name in METRIC_NAMES:
            self.values[name].extend(np.asarray(per_image[name], np.float64)[keep].tolist())

    @property
    def images(self) -> int:
        return len(self.values["silog"])

    def result(self) -> dict[str, float]:
        if not self.images:
            raise ValueError("no image with valid ground truth was evaluated")
        return {name: float(np.mean(v)) for name, v in self.values.items()}


def format_metrics_table(rows: dict[str, dict[str, float]]) -> str:
    """The paper's Table IV columns for each row: SILog, SqRel, AbsRel, MAE, RMSE, iRMSE, deltas."""
    header = f"{'':<10}" + "".join(f"{name:>9}" for name in METRIC_NAMES)
    lines = [header]
    for label, metrics in rows.items():
        lines.append(f"{label:<10}" + "".join(f"{metrics[name]:>9.3f}" for name in METRIC_NAMES))
    return "\n".join(lines)
