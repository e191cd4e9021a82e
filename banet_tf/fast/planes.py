"""Per-pixel operations over a few stacked maps, computed between their planes.

A stack of N maps is (B, H, W, N); with N = 5 every pixel is a five-value
row, and a softmax, sum or affine map over that last axis costs LiteRT far
more than its arithmetic, row by row. As (B, N, H*W) planes (`to_planes`, a
transpose) the same operation is element-wise between N long vectors, and
the converter cancels a transpose to planes against the transpose from
planes before it, so consecutive map operations share one. Each function is
the plain operation (`tests/test_planes.py`).
"""

from __future__ import annotations

import functools

import numpy as np
import tensorflow as tf


def to_planes(maps):
    """(B, H, W, N) to (B, N, H*W): one plane per map (a transpose)."""
    _, h, w, n = maps.shape
    return tf.transpose(tf.reshape(maps, [-1, h * w, n]), [0, 2, 1])


def from_planes(planes, h: int, w: int):
    """The inverse of `to_planes`."""
    n = planes.shape[1]
    return tf.reshape(tf.transpose(planes, [0, 2, 1]), [-1, h, w, n])


def softmax_over_maps(logits):
    """Eq. 2: the softmax over the N maps (last axis) of (B, H, W, N) logits, computed on planes.

    `exp(l - max l) / sum exp(l - max l)`, the same function as
    `tf.nn.softmax(logits, -1)`, but as element-wise operations between N
    planes: LiteRT's softmax over five channels runs a five-element row per
    pixel.
    """
    _, h, w, _ = logits.shape
    planes = to_planes(logits)
    planes = tf.exp(planes - tf.reduce_max(planes, axis=1, keepdims=True))
    return from_planes(planes / tf.reduce_sum(planes, axis=1, keepdims=True), h, w)


def fuse_attention(attention, features):
    """Eq. 3 before the sigmoid: `sum_i A_i * f_i` over the last axis, kept as a channel.

    Summed over planes (`to_planes`): a sum over five channels is as slow as
    the softmax under LiteRT, and the transpose of `attention` cancels the one
    that `softmax_over_maps` ends with.
    """
    _, h, w, _ = attention.shape
    total = tf.reduce_sum(to_planes(attention) * to_planes(features), axis=1, keepdims=True)
    return tf.reshape(total, [-1, h, w, 1])


def add_maps(stacks):
    """The sum of (B, H, W, N) map stacks, computed on their planes (`to_planes`)."""
    _, h, w, _ = stacks[0].shape
    return from_planes(functools.reduce(tf.add, [to_planes(x) for x in stacks]), h, w)


def inference_affine(layer, dtype=tf.float32):
    """`(scale, offset)` of BN `layer`'s inference affine map (Keras 3 or tf_keras), from its variables, in `dtype`."""
    channels = layer.moving_mean.shape[-1]
    gamma = tf.cast(layer.gamma, dtype) if layer.scale else tf.ones([channels], dtype)
    beta = tf.cast(layer.beta, dtype) if layer.center else tf.zeros([channels], dtype)
    return batchnorm_affine(gamma, beta, tf.cast(layer.moving_mean, dtype), tf.cast(layer.moving_variance, dtype),
                            layer.epsilon)


def _inference_affine(layer, inputs):
    """`(x, scale, offset)`: `inputs` in float32 at least (as Keras' BN computes) and `layer`'s inference affine map."""
    x = tf.cast(inputs, tf.float64 if inputs.dtype == tf.float64 else tf.float32)
    return (x, *inference_affine(layer, x.dtype))


def batchnorm_on_planes(layer, inputs):
    """Inference-mode BN of `layer` (Keras 3 or tf_keras, last axis) on (B, H, W, N) `inputs`, computed on planes.

    Computed in float32 at least, as Keras' BN does; returns that dtype.
    """
    _, h, w, _ = inputs.shape
    x, scale, offset = _inference_affine(layer, inputs)
    return from_planes(to_planes(x) * scale[:, None] + offset[:, None], h, w)


def batchnorm_as_depthwise(layer, inputs):
    """Inference-mode BN of `layer` (Keras 3 or tf_keras, last axis) on (B, H, W, C) `inputs`, as a 1x1 depthwise conv.

    `depthwise_conv2d(x, scale) + offset`: one DEPTHWISE_CONV_2D under LiteRT
    (a ReLU after it fused), where `x * scale + offset` is a MUL and an ADD.
    Computed in float32 at least; returns that dtype.
    """
    x, scale, offset = _inference_affine(layer, inputs)
    kernel = tf.reshape(scale, [1, 1, -1, 1])
    return tf.nn.bias_add(tf.nn.depthwise_conv2d(x, kernel, [1, 1, 1, 1], "VALID"), offset)


def batchnorm_affine(gamma, beta, mean, variance, epsilon):
    """`(scale, offset)` of inference-mode BatchNormalization: `x * scale + offset`.

    Works on numpy arrays and TensorFlow tensors alike.
    """
    scale = gamma * (variance + epsilon) ** -0.5
    return scale, beta - mean * scale



@functools.cache
def bilinear_matrix(size: int, factor: int) -> np.ndarray:
    """(size * factor, size): row o holds the weights of `tf.image.resize`'s bilinear output o along one axis.

    Half-pixel centres, as Keras' `UpSampling2D(interpolation="bilinear")`:
    output o samples input coordinate `(o + 0.5) / factor - 0.5`, clamped to
    the edges, from its two neighbours.
    """
    out = np.arange(size * factor)
    source = np.clip((out + 0.5) / factor - 0.5, 0, size - 1)
    low = np.floor(source).astype(int)
    high = np.minimum(low + 1, size - 1)
    t = source - low
    matrix = np.zeros((size * factor, size), np.float64)
    np.add.at(matrix, (out, low), 1 - t)
    np.add.at(matrix, (out, high), t)
    return matrix


def upsample_bilinear_to_planes(cells, factor: int):
    """Bilinear upsampling by `factor` of (B, h, w, N) maps, as (B, N, h * factor * w * factor) planes.

    The same function as `UpSampling2D(factor, interpolation="bilinear")`,
    separable: one matrix product along the rows, one along the columns
    (`bilinear_matrix`). Under LiteRT that is two FULLY_CONNECTED ops whose
    second writes the planes directly; a RESIZE_BILINEAR of few channels,
    and the transpose that puts its output on planes, cost several times as
    much.
    """
    _, h, w, n = cells.shape
    rows = tf.constant(bilinear_matrix(h, factor).T, cells.dtype)  # (h, H)
    columns = tf.constant(bilinear_matrix(w, factor).T, cells.dtype)  # (w, W)
    x = tf.matmul(tf.transpose(cells, [0, 3, 2, 1]), rows)  # (B, N, w, H)
    x = tf.matmul(tf.transpose(x, [0, 1, 3, 2]), columns)  # (B, N, H, W)
    return tf.reshape(x, [-1, n, h * factor * w * factor])


def upsample_bilinear(cells, factor: int):
    """`UpSampling2D(factor, interpolation="bilinear")` of (B, h, w, N) maps, back in (B, H, W, N).

    The planes of `upsample_bilinear_to_planes`, transposed back; the map
    addition after the global context cancels that transpose under LiteRT
    (`banet_tf.layers.MapAddition`).
    """
    _, h, w, _ = cells.shape
    return from_planes(upsample_bilinear_to_planes(cells, factor), h * factor, w * factor)


def average_pool_planes(maps, pool: int):
    """`AveragePooling2D(pool)` of (B, H, W, N) maps, as (B, H / pool, W / pool, N) cells: two matrix products.

    The maps go to planes (`to_planes`, the transpose that the converter
    cancels against the stacking's), are averaged over each cell's `pool`
    columns by one product and over its `pool` rows by another; under
    LiteRT two FULLY_CONNECTED ops read the planes once, where average
    pooling of few channels runs far below the memory's speed.
    """
    _, h, w, n = maps.shape
    cell = np.full((pool, 1), 1.0 / pool)
    columns = tf.constant(np.kron(np.eye(w // pool), cell), maps.dtype)  # (W, W / pool)
    rows = tf.constant(np.kron(np.eye(h // pool), cell), maps.dtype)  # (H, H / pool)
    x = tf.matmul(tf.reshape(to_planes(maps), [-1, n, h, w]), columns)  # (B, N, H, w)
    x = tf.matmul(tf.transpose(x, [0, 1, 3, 2]), rows)  # (B, N, w, h)
    return tf.transpose(x, [0, 3, 2, 1])  # (B, h, w, N)
