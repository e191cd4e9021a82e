"""Training losses on sparse ground truth: SILog (KITTI) and L1 (DIODE).

Both compare the prediction with the ground truth at network resolution
(the half-sampled, valid-aware ground truth of `banet_tf.data.pipeline`) and
only where the mask is set; there is no densification. Pure functions, with
thin serializable `keras.losses.Loss` wrappers whose `y_true` stacks depth
and mask on the last axis.

Reference: the paper trains with SILog on KITTI and L1 on DIODE (Section IV);
SILog with a variance focus as in Lee et al., "From Big to Small" (BTS), 2019.
"""

from __future__ import annotations

import keras
import tensorflow as tf

LOSSES = ("silog", "l1")
MIN_DEPTH_M = 1e-3


def silog_loss(pred, gt, mask, variance_focus: float = 0.85, scale: float = 10.0):
    """Scale-invariant log loss over the valid pixels of the batch.

    `scale * sqrt(mean(d^2) - variance_focus * mean(d)^2)` with
    `d = ln(pred) - ln(gt)`. `variance_focus = 1` is the fully scale-invariant
    error; below 1 it also penalises a global scale error.

    Args:
        pred, gt: Depth in metres, same shape.
        mask: Same shape, nonzero = valid ground truth.
        variance_focus: lambda in [0, 1].
        scale: Output factor (10 keeps it near the magnitude of the devkit's SILog / 10).

    Returns:
        Scalar float32 loss; 0 when no pixel is valid.
    """
    pred, gt = tf.cast(pred, tf.float32), tf.cast(gt, tf.float32)
    weight = tf.cast(tf.cast(mask, tf.bool) & (gt > 0), tf.float32)
    count = tf.reduce_sum(weight)
    d = (tf.math.log(tf.maximum(pred, MIN_DEPTH_M)) - tf.math.log(tf.maximum(gt, MIN_DEPTH_M))) * weight
    mean_d = tf.reduce_sum(d) / tf.maximum(count, 1.0)
    mean_d2 = tf.reduce_sum(d * d) / tf.maximum(count, 1.0)
    value = scale * tf.sqrt(tf.maximum(mean_d2 - variance_focus * mean_d * mean_d, 1e-12))
    return tf.where(count > 0, value, 0.0)


def l1_loss(pred, gt, mask):
    """Mean absolute error in metres over the valid pixels of the batch; 0 when none is valid."""
    pred, gt = tf.cast(pred, tf.float32), tf.cast(gt, tf.float32)
    weight = tf.cast(tf.cast(mask, tf.bool) & (gt > 0), tf.float32)
    count = tf.reduce_sum(weight)
    return tf.where(count > 0, tf.reduce_sum(tf.abs(pred - gt) * weight) / tf.maximum(count, 1.0), 0.0)


def get_loss(name: str, variance_focus: float = 0.85):
    """The loss function `(pred, gt, mask) -> scalar` named `name`."""
    if name == "silog":
        return lambda pred, gt, mask: silog_loss(pred, gt, mask, variance_focus)
    if name == "l1":
        return l1_loss
    raise ValueError(f"Unknown loss {name!r}. Valid losses: {', '.join(LOSSES)}.")


@keras.saving.register_keras_serializable(package="banet_tf")
class SILogLoss(keras.losses.Loss):
    """`silog_loss` for `model.compile`: `y_true` is `concat([depth, mask], -1)`."""

    def __init__(self, variance_focus=0.85, scale=10.0, name="silog", **kwargs):
        super().__init__(name=name, **kwargs)
        self.variance_focus, self.scale = variance_focus, scale

    def call(self, y_true, y_pred):
        return silog_loss(y_pred, y_true[..., :1], y_true[..., 1:2], self.variance_focus, self.scale)

    def get_config(self):
        return {**super().get_config(), "variance_focus": self.variance_focus, "scale": self.scale}


@keras.saving.register_keras_serializable(package="banet_tf")
class MaskedL1Loss(keras.losses.Loss):
    """`l1_loss` for `model.compile`: `y_true` is `concat([depth, mask], -1)`."""

    def __init__(self, name="masked_l1", **kwargs):
        super().__init__(name=name, **kwargs)

    def call(self, y_true, y_pred):
        return l1_loss(y_pred, y_true[..., :1], y_true[..., 1:2])
