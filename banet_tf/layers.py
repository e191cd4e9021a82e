"""The few layers BANet needs that Keras does not ship.

Everything else in the model is a stock Keras layer, so that a saved model
loads in Keras' safe mode and converts to builtin TFLite ops. Importing this
module registers the layers; `banet_tf.load_model` does it for you.
"""

from __future__ import annotations

import functools

import keras
import numpy as np
import tensorflow as tf

PACKAGE = "banet_tf"

# Per-backbone input normalisation, matching how each backbone's ImageNet
# weights were trained (keras.applications' `preprocess_input` modes).
PREPROCESSING_MODES = ("torch", "caffe", "tf")
_IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
_IMAGENET_STD_RGB = (0.229, 0.224, 0.225)
_CAFFE_MEAN_BGR = (103.939, 116.779, 123.68)


def preprocess_images(images, mode: str, dtype="float32"):
    """RGB in [0, 255] to the backbone's input range (see `ImagePreprocessing`)."""
    images = tf.cast(images, dtype)
    if mode == "torch":
        mean = tf.constant([m * 255.0 for m in _IMAGENET_MEAN_RGB], dtype)
        std = tf.constant([s * 255.0 for s in _IMAGENET_STD_RGB], dtype)
        return (images - mean) / std
    if mode == "caffe":
        return images[..., ::-1] - tf.constant(_CAFFE_MEAN_BGR, dtype)
    return images / 127.5 - 1.0


@keras.saving.register_keras_serializable(package=PACKAGE)
class ImagePreprocessing(keras.layers.Layer):
    """Maps RGB in [0, 255] to what the backbone was trained on.

    Keeping this inside the model lets an exported model take a raw camera
    frame (uint8 cast to float) with no host-side normalisation.

    Args:
        mode: `"torch"` (scale to [0, 1], ImageNet mean/std; DenseNets),
            `"caffe"` (RGB to BGR, subtract the BGR mean; ResNet50) or
            `"tf"` (scale to [-1, 1]; MobileNetV2).
    """

    def __init__(self, mode="torch", **kwargs):
        super().__init__(**kwargs)
        if mode not in PREPROCESSING_MODES:
            raise ValueError(
                f"Unknown preprocessing mode {mode!r}. Valid modes: {', '.join(PREPROCESSING_MODES)}."
            )
        self.mode = mode

    def call(self, images):
        return preprocess_images(images, self.mode, self.compute_dtype)

    def compute_output_shape(self, input_shape):
        return input_shape

    def get_config(self):
        return {**super().get_config(), "mode": self.mode}


@keras.saving.register_keras_serializable(package=PACKAGE)
class DepthToSpace(keras.layers.Layer):
    """`tf.nn.depth_to_space`: (H, W, b*b*C) to (b*H, b*W, C).

    The paper's D2S transform (Section III-A): a stride-`b` stage becomes a
    full-resolution map without any upsampling weights.

    Args:
        block_size: The spatial factor `b`, the stage's stride.
    """

    def __init__(self, block_size, **kwargs):
        super().__init__(**kwargs)
        if not isinstance(block_size, int) or block_size < 1:
            raise ValueError(f"block_size must be a positive int. Received: block_size={block_size!r}")
        self.block_size = block_size

    def call(self, inputs):
        if self.block_size == 1:
            return inputs
        return tf.nn.depth_to_space(inputs, self.block_size)

    def compute_output_shape(self, input_shape):
        b = self.block_size
        n, h, w, c = input_shape
        if c is not None and c % (b * b):
            raise ValueError(
                f"DepthToSpace({b}) needs channels divisible by {b * b}. Received: input_shape={input_shape}"
            )
        return (
            n,
            None if h is None else h * b,
            None if w is None else w * b,
            None if c is None else c // (b * b),
        )

    def get_config(self):
        return {**super().get_config(), "block_size": self.block_size}


def fuse_attention(attention, features):
    """Eq. 3 before the sigmoid: `sum_i A_i * f_i` over the last axis, kept as a channel."""
    return tf.reduce_sum(attention * features, axis=-1, keepdims=True)


@keras.saving.register_keras_serializable(package=PACKAGE)
class AttentionFusion(keras.layers.Layer):
    """The paper's Eq. 3 before the sigmoid: `D_u = sum_i A_i * f_i` per pixel.

    Called on `[A, F]`, two (B, H, W, N) tensors: the softmax attention
    weights and the N stage-wise feature maps. Returns (B, H, W, 1).
    """

    def call(self, inputs):
        return fuse_attention(*inputs)

    def compute_output_shape(self, input_shape):
        attention_shape, features_shape = input_shape
        if tuple(attention_shape) != tuple(features_shape):
            raise ValueError(
                "AttentionFusion needs attention and features of the same shape. "
                f"Received: {attention_shape} and {features_shape}"
            )
        return (*attention_shape[:-1], 1)


ATTENTION_DIRECTIONS = ("forward", "backward")


def attention_inputs(n: int, i: int, direction: str, markov: bool = False) -> tuple[int, int]:
    """The maps `[lo, hi)` of `s_1..s_n` that attention `a_i` (0-based `i`) sees (Eq. 1).

    Forward: `a_i` sees `s_1..s_i`; backward: `s_i..s_n`. BANet-Markov keeps
    only the neighbour: `s_{i-1}, s_i` forward and `s_i, s_{i+1}` backward.
    """
    if direction == "forward":
        return (max(0, i - 1) if markov else 0), i + 1
    if direction == "backward":
        return i, (min(n, i + 2) if markov else n)
    raise ValueError(f"Unknown direction {direction!r}. Valid directions: {', '.join(ATTENTION_DIRECTIONS)}.")


def assemble_attention_kernel(kernels, ranges, dtype="float32"):
    """One (k, k, n, n) kernel from the n kernels of `a_i`, each (k, k, hi - lo, 1) over maps `[lo, hi)`.

    Column i holds `a_i`'s kernel at input channels `[lo, hi)` and exact zeros
    elsewhere, so one convolution computes all n maps.
    """
    n, k = len(ranges), int(kernels[0].shape[0])
    columns = []
    for kernel, (lo, hi) in zip(kernels, ranges):
        kernel = tf.cast(kernel, dtype)
        columns.append(tf.pad(kernel, [[0, 0], [0, 0], [lo, n - hi], [0, 0]]) if (lo, hi) != (0, n) else kernel)
    return tf.concat(columns, axis=3)


# The attention and local-context convolutions run on 4x4 space-to-depth blocks
# of the maps (`conv_same_on_blocks`).
ATTENTION_BLOCK = 4


@functools.lru_cache(maxsize=None)
def space_to_depth_kernel_index(k: int, n_in: int, n_out: int, block: int) -> np.ndarray:
    """Where each tap of a `(k', k', b*b*n_in, b*b*n_out)` kernel comes from in a flat `(k, k, n_in, n_out)` one.

    A stride-1 `SAME` convolution with an odd `k x k` kernel on a map whose
    sides are multiples of `b` equals, exactly, a stride-1 `SAME` convolution
    with a `k' x k'` kernel (`k' = 2 * ceil((k // 2) / b) + 1`) on the map's
    `space_to_depth(b)`, followed by `depth_to_space(b)`. Output sub-pixel
    `(a_o, c_o)` of block `(y, x)` is pixel `(b*y + a_o, b*x + c_o)`; its tap
    `(u, v)` reads pixel `(b*y + a_o + u - k//2, ...)`, which is sub-pixel
    `(a_i, c_i)` of block `(y + p, x + q)`. Zero padding outside the map is
    zero padding outside the blocks, as the sides divide by `b`.

    Returns:
        int array of the new kernel's shape; entries that no tap maps to hold
        `k * k * n_in * n_out`, the index of an appended zero.
    """
    r = k // 2
    r_blocks = -(-r // block)
    k_blocks = 2 * r_blocks + 1
    index = np.full((k_blocks, k_blocks, block * block * n_in, block * block * n_out), k * k * n_in * n_out)
    taps = np.arange(k * k * n_in * n_out).reshape(k, k, n_in, n_out)
    for a_o in range(block):
        for c_o in range(block):
            out = (a_o * block + c_o) * n_out
            for u in range(k):
                p, a_i = divmod(a_o + u - r, block)
                for v in range(k):
                    q, c_i = divmod(c_o + v - r, block)
                    inp = (a_i * block + c_i) * n_in
                    index[p + r_blocks, q + r_blocks, inp:inp + n_in, out:out + n_out] = taps[u, v]
    return index


def conv_same_on_blocks(x, kernel, bias, block: int = ATTENTION_BLOCK):
    """`conv2d(x, kernel, SAME) + bias` computed on `block x block` space-to-depth blocks of `x`.

    The same function (`space_to_depth_kernel_index`); for maps with few
    channels it is much cheaper, as a convolution with b*b times the channels
    on 1/b^2 of the pixels suits the CPU's GEMM kernels. Under LiteRT (2
    threads) a 9x9 5->5 convolution at 192x608 takes 18.7 ms in int8 and
    12.7 ms in float32; its 3x3 80->80 form on 4x4 blocks, with the
    space-to-depth and back, 11.1 and 12.7 ms (2x2 blocks: 11.8 and 14.4 ms).
    Falls back to the plain convolution when a side of `x` is unknown or does
    not divide by `block`.
    """
    h, w = x.shape[1], x.shape[2]
    if block == 1 or h is None or w is None or h % block or w % block:
        return tf.nn.conv2d(x, kernel, 1, "SAME") + bias
    k, _, n_in, n_out = (int(d) for d in kernel.shape)
    index = space_to_depth_kernel_index(k, n_in, n_out, block)
    taps = tf.concat([tf.reshape(kernel, [-1]), tf.zeros([1], kernel.dtype)], axis=0)
    blocks = tf.nn.conv2d(tf.nn.space_to_depth(x, block), tf.gather(taps, index), 1, "SAME")
    return tf.nn.depth_to_space(blocks + tf.tile(bias, [block * block]), block)


def directional_attention(maps, kernels, biases, ranges, dtype="float32"):
    """`a_1..a_n` of Eq. 1 on the stacked maps (B, H, W, n), as one `same`-padded convolution."""
    bias = tf.cast(tf.concat(biases, axis=0), dtype)
    return conv_same_on_blocks(maps, assemble_attention_kernel(kernels, ranges, dtype), bias)


@keras.saving.register_keras_serializable(package=PACKAGE)
class DirectionalAttention(keras.layers.Layer):
    """The forward or backward attention maps `a_1..a_n` of Eq. 1, as one convolution.

    Each `a_i` is a `k x k` convolution (k = 9) over its own subset of the
    maps `s_1..s_n` (`attention_inputs`), with its own kernel and bias: the
    paper's parameters exactly. The n small convolutions are run as one
    `n -> n` convolution whose kernel is assembled from theirs, with zeros
    where `a_i` may not look. That is the same function (the zeros are
    exact), at a fraction of the cost: five one-channel-output 9x9
    convolutions are dominated by per-op overhead and memory traffic on a
    CPU, and after export the assembled kernel is one constant. The
    convolution itself runs on space-to-depth blocks (`conv_same_on_blocks`).

    Called on the maps stacked as (B, H, W, n); returns `a_1..a_n` stacked
    as (B, H, W, n), `G^f` (or `G^b`) of the paper.

    Args:
        direction: `"forward"` or `"backward"`.
        markov: BANet-Markov's neighbour-only attention.
        kernel_size: The side of each kernel (9 in the paper).
    """

    def __init__(self, direction, markov=False, kernel_size=9, **kwargs):
        super().__init__(**kwargs)
        attention_inputs(1, 0, direction)  # validates the direction
        if not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be a positive odd int. Received: kernel_size={kernel_size!r}")
        self.direction, self.markov, self.kernel_size = direction, bool(markov), kernel_size

    def input_ranges(self, n: int) -> list[tuple[int, int]]:
        """`[lo, hi)` of the maps that output i sees, for each of the n outputs."""
        return [attention_inputs(n, i, self.direction, self.markov) for i in range(n)]

    def build(self, input_shape):
        n = input_shape[-1]
        if n is None:
            raise ValueError(f"{type(self).__name__} needs a known number of maps. Received: input_shape={input_shape}")
        self.ranges = self.input_ranges(n)
        k = self.kernel_size
        self.kernels = [
            self.add_weight(name=f"kernel_{i + 1}", shape=(k, k, hi - lo, 1), initializer="glorot_uniform")
            for i, (lo, hi) in enumerate(self.ranges)
        ]
        self.biases = [self.add_weight(name=f"bias_{i + 1}", shape=(1,), initializer="zeros") for i in range(n)]

    def assembled_kernel(self):
        """The (k, k, n, n) kernel of the single convolution: column i is `a_i`'s kernel, zero-padded."""
        return assemble_attention_kernel(self.kernels, self.ranges, self.compute_dtype)

    def call(self, inputs):
        return directional_attention(inputs, self.kernels, self.biases, self.ranges, self.compute_dtype)

    def macs_per_pixel(self) -> int:
        """Multiply-accumulates per output pixel of the n convolutions of the paper (zeros not counted)."""
        return sum(self.kernel_size**2 * (hi - lo) for lo, hi in self.ranges)

    def compute_output_shape(self, input_shape):
        return input_shape

    def get_config(self):
        return {**super().get_config(), "direction": self.direction, "markov": self.markov,
                "kernel_size": self.kernel_size}


class MapwiseInputs:
    """Mixin for a `DirectionalAttention` class: output i sees map i only; no direction in the config.

    Shared by `MapwiseConvolution` and its tf_keras twin.
    """

    def __init__(self, kernel_size=9, **kwargs):
        super().__init__("forward", markov=False, kernel_size=kernel_size, **kwargs)

    def input_ranges(self, n: int) -> list[tuple[int, int]]:
        return [(i, i + 1) for i in range(n)]

    def get_config(self):
        config = super().get_config()
        del config["direction"], config["markov"]
        return config


@keras.saving.register_keras_serializable(package=PACKAGE)
class MapwiseConvolution(MapwiseInputs, DirectionalAttention):
    """n `k x k` convolutions on n stacked maps, convolution i on map i only.

    BANet-Local's local context (Section III-A): each D2S module's 9x9 conv,
    for the n modules of one role at once. Each map has its own kernel
    (k, k, 1, 1) and bias, the parameters of n single-map convolutions; they
    run as one convolution whose kernel is diagonal in the maps, in
    `conv_same_on_blocks`' block form. Under LiteRT that is several times
    faster than a depthwise convolution on few channels (which does not fill
    a SIMD vector) or n separate ones.

    Args:
        kernel_size: The side of each kernel (9 in the paper).
    """
