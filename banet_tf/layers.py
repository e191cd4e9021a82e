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
    planes. A softmax over five channels is a five-element row per pixel:
    under LiteRT it takes 3.4 ms at 192x608, against about 1 ms for the
    planes and their transpose.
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


@keras.saving.register_keras_serializable(package=PACKAGE)
class MapSoftmax(keras.layers.Layer):
    """Eq. 2's softmax over the N maps of (B, H, W, N) logits (`softmax_over_maps`)."""

    def call(self, logits):
        return softmax_over_maps(logits)

    def compute_output_shape(self, input_shape):
        return input_shape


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


def batchnorm_affine(gamma, beta, mean, variance, epsilon):
    """`(scale, offset)` of inference-mode BatchNormalization: `x * scale + offset`.

    Works on numpy arrays and TensorFlow tensors alike.
    """
    scale = gamma * (variance + epsilon) ** -0.5
    return scale, beta - mean * scale


def add_maps(stacks):
    """The sum of (B, H, W, N) map stacks, computed on their planes (`to_planes`)."""
    _, h, w, _ = stacks[0].shape
    return from_planes(functools.reduce(tf.add, [to_planes(x) for x in stacks]), h, w)


@keras.saving.register_keras_serializable(package=PACKAGE)
class MapAddition(keras.layers.Layer):
    """The sum of (B, H, W, N) map stacks of one shape, computed on planes (`add_maps`).

    The same function as `keras.layers.Add`. Under LiteRT the converter
    cancels each transpose to planes against a transpose from planes that
    produced the stack (`banet_tf.models.head.concatenate_maps`, BANet-Local's
    context), so the D2S modules' last steps run on the planes that the
    stacking made and that the attention takes: in int8 the only transpose
    left between them is the global context's (0.3 ms for five maps at
    192x608).
    """

    def call(self, inputs):
        return add_maps(inputs)

    def compute_output_shape(self, input_shape):
        if len({tuple(shape) for shape in input_shape}) != 1:
            raise ValueError(f"MapAddition needs stacks of one shape. Received: {input_shape}")
        return input_shape[0]


@keras.saving.register_keras_serializable(package=PACKAGE)
class MapBatchNormalization(keras.layers.BatchNormalization):
    """BatchNormalization over the last axis of (B, H, W, N) maps whose inference runs on their planes.

    Training is BatchNormalization's own (batch statistics, moving
    averages). In inference the same per-map affine map,
    `x * s + (beta - mean * s)` with `s = gamma / sqrt(var + eps)`, is
    applied to the N planes (`to_planes`; `batchnorm_on_planes`): a scale
    and an offset per plane. Under LiteRT the transpose to planes cancels the
    one that `MapAddition` ends with, as the attention's cancels the one this
    ends with; the MUL and the ADD (with the ReLU after it fused) take
    0.22 ms in int8 for five maps at 192x608. The stage BNs, on many
    channels, stay stock.
    """

    def call(self, inputs, training=None, mask=None):
        if (training and self.trainable) or mask is not None or self.renorm or len(inputs.shape) != 4 \
                or self.axis not in (-1, 3):
            return super().call(inputs, training=training, mask=mask)
        return tf.cast(batchnorm_on_planes(self, inputs), self.compute_dtype)


def batchnorm_on_planes(layer, inputs):
    """Inference-mode BN of `layer` (Keras 3 or tf_keras, last axis) on (B, H, W, N) `inputs`, computed on planes.

    Computed in float32 at least, as Keras' BN does; returns that dtype.
    """
    x = tf.cast(inputs, tf.float64 if inputs.dtype == tf.float64 else tf.float32)
    _, h, w, channels = inputs.shape
    gamma = tf.cast(layer.gamma, x.dtype) if layer.scale else tf.ones([channels], x.dtype)
    beta = tf.cast(layer.beta, x.dtype) if layer.center else tf.zeros([channels], x.dtype)
    scale, offset = batchnorm_affine(gamma, beta, tf.cast(layer.moving_mean, x.dtype),
                                     tf.cast(layer.moving_variance, x.dtype), layer.epsilon)
    return from_planes(to_planes(x) * scale[:, None] + offset[:, None], h, w)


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


def assemble_attention_kernel(kernels, ranges, dtype="float32", maps=None):
    """One (k, k, m, n) kernel from the n kernels of `a_i`, each (k, k, hi - lo, 1) over maps `[lo, hi)` of m.

    Column i holds `a_i`'s kernel at input channels `[lo, hi)` and exact zeros
    elsewhere, so one convolution computes all n maps. `maps` (m) defaults
    to n.
    """
    m = len(ranges) if maps is None else maps
    columns = []
    for kernel, (lo, hi) in zip(kernels, ranges, strict=True):
        kernel = tf.cast(kernel, dtype)
        columns.append(tf.pad(kernel, [[0, 0], [0, 0], [lo, m - hi], [0, 0]]) if (lo, hi) != (0, m) else kernel)
    return tf.concat(columns, axis=3)


# The attention and local-context convolutions run on blocks of 2 rows x 4
# columns of the maps (`conv_same_on_blocks`).
ATTENTION_BLOCK = (2, 4)


def block_shape(block) -> tuple[int, int]:
    """`(rows, columns)` of a block: an int `b` is `(b, b)`; the columns must be a multiple of the rows."""
    rows, columns = (block, block) if isinstance(block, int) else (int(block[0]), int(block[1]))
    if rows < 1 or columns < rows or columns % rows:
        raise ValueError(f"A block's columns must be a positive multiple of its rows. Received: block={block!r}")
    return rows, columns


def _block_channel(row: int, column: int, rows: int) -> int:
    """The position of sub-pixel `(row, column)` among a block's `rows * columns` (see `to_blocks`)."""
    return (column // rows) * rows * rows + row * rows + column % rows


@functools.cache
def space_to_depth_kernel_index(k: int, n_in: int, n_out: int, block) -> np.ndarray:
    """Where each tap of a kernel on `to_blocks` blocks comes from in a flat `(k, k, n_in, n_out)` one.

    A stride-1 `SAME` convolution with an odd `k x k` kernel on a map whose
    sides are multiples of the block's equals, exactly, a stride-1 `SAME`
    convolution on the map's blocks (`to_blocks`, `p x q` pixels each)
    followed by `from_blocks`; the block kernel is
    `(2 * ceil((k // 2) / p) + 1, 2 * ceil((k // 2) / q) + 1, p*q*n_in, p*q*n_out)`.
    Output sub-pixel `(a_o, c_o)` of block `(y, x)` is pixel
    `(p*y + a_o, q*x + c_o)`; its tap `(u, v)` reads pixel
    `(p*y + a_o + u - k//2, q*x + c_o + v - k//2)`, which is sub-pixel
    `(a_i, c_i)` of block `(y + dy, x + dx)`. Zero padding outside the map is
    zero padding outside the blocks, as the sides divide by the block's.

    Returns:
        int array of the block kernel's shape; entries that no tap maps to
        hold `k * k * n_in * n_out`, the index of an appended zero.
    """
    rows, columns = block_shape(block)
    r = k // 2
    r_rows, r_columns = -(-r // rows), -(-r // columns)
    index = np.full((2 * r_rows + 1, 2 * r_columns + 1, rows * columns * n_in, rows * columns * n_out),
                    k * k * n_in * n_out)
    taps = np.arange(k * k * n_in * n_out).reshape(k, k, n_in, n_out)
    for a_o in range(rows):
        for c_o in range(columns):
            out = _block_channel(a_o, c_o, rows) * n_out
            for u in range(k):
                dy, a_i = divmod(a_o + u - r, rows)
                for v in range(k):
                    dx, c_i = divmod(c_o + v - r, columns)
                    inp = _block_channel(a_i, c_i, rows) * n_in
                    index[dy + r_rows, dx + r_columns, inp:inp + n_in, out:out + n_out] = taps[u, v]
    return index


def block_kernel(kernel, block):
    """The kernel of `kernel`'s convolution on `to_blocks` blocks, gathered from its taps (exact zeros elsewhere)."""
    k, _, n_in, n_out = (int(d) for d in kernel.shape)
    index = space_to_depth_kernel_index(k, n_in, n_out, block_shape(block))
    return tf.gather(tf.concat([tf.reshape(kernel, [-1]), tf.zeros([1], kernel.dtype)], axis=0), index)


def to_blocks(x, block):
    """(B, H, W, C) to (B, H/p, W/q, p*q*C): each `p x q` block of pixels as one pixel.

    `space_to_depth(p)`, then a reshape that joins `q/p` neighbouring columns
    of `p x p` blocks: no data moves for it (NHWC). Sub-pixel `(a, c)` of a
    block is at channels `_block_channel(a, c, p) * C` onwards.
    """
    rows, columns = block_shape(block)
    _, h, w, c = x.shape
    if rows > 1:
        x = tf.nn.space_to_depth(x, rows)
    if columns > rows:
        x = tf.reshape(x, [-1, h // rows, w // columns, rows * columns * c])
    return x


def from_blocks(x, block):
    """The inverse of `to_blocks`."""
    rows, columns = block_shape(block)
    _, h, w, c = x.shape
    if columns > rows:
        x = tf.reshape(x, [-1, h, w * (columns // rows), c // (columns // rows)])
    return tf.nn.depth_to_space(x, rows) if rows > 1 else x


def conv_same_on_blocks(x, kernel, bias, block=ATTENTION_BLOCK):
    """`conv2d(x, kernel, SAME) + bias` computed on blocks of `x` (`to_blocks`).

    The same function (`space_to_depth_kernel_index`); for maps with few
    channels it is much cheaper, as a convolution with p*q times the channels
    on 1/(p*q) of the pixels suits the CPU's GEMM kernels. Under LiteRT (2
    threads) a 9x9 5->5 int8 convolution at 192x608 takes 18.7 ms; on 4x4
    blocks (a 3x3 80->80 convolution), with the space-to-depth and back,
    11.0 ms; on 2x4 blocks (5x3, 40->40) 9.6 ms.
    Falls back to the plain convolution when a side of `x` is unknown or does
    not divide by the block's.
    """
    rows, columns = block_shape(block)
    h, w = x.shape[1], x.shape[2]
    if rows * columns == 1 or h is None or w is None or h % rows or w % columns:
        return tf.nn.conv2d(x, kernel, 1, "SAME") + bias
    blocks = tf.nn.conv2d(to_blocks(x, (rows, columns)), block_kernel(kernel, (rows, columns)), 1, "SAME")
    return from_blocks(blocks + tf.tile(bias, [rows * columns]), (rows, columns))


def attention_windows(ranges, n: int) -> tuple[int, list[int]]:
    """`(width, starts)`: the maps `[start_i, start_i + width)` that cover each output's `[lo, hi)`.

    `width` is the widest range; a narrower one gets the window that starts
    at its `lo`, or ends at map n.
    """
    width = max(hi - lo for lo, hi in ranges)
    return width, [min(lo, n - width) for lo, _ in ranges]


def _span(ranges) -> tuple[int, int]:
    return min(lo for lo, _ in ranges), max(hi for _, hi in ranges)


def attention_parts(ranges) -> list[tuple[int, int]]:
    """The outputs `[t0, t1)` of each dense convolution that computes them: one, or two if that executes fewer MACs.

    A convolution computes outputs `[t0, t1)` from all the maps any of them
    sees. For the forward attention of five maps, `a_1..a_3` from
    `s_1..s_3` and `a_4, a_5` from all five execute 19 of the 25 map pairs
    of one 5 -> 5 convolution (the paper's Eq. 1 has 15); so do `a_1, a_2`
    from `s_1, s_2` and `a_3..a_5` from all five, but that takes 0.3 ms
    longer under LiteRT, in int8 at 192x608.
    """
    def cost(part):
        lo, hi = _span(ranges[part[0]:part[1]])
        return (part[1] - part[0]) * (hi - lo)

    def key(parts):  # fewer map pairs; at a tie, the smaller largest part (measured faster)
        costs = [cost(part) for part in parts]
        return sum(costs), max(costs)

    n = len(ranges)
    return min([[(0, n)], *([(0, t), (t, n)] for t in range(1, n))], key=key)


def directional_attention(maps, kernels, biases, ranges, dtype="float32"):
    """`a_1..a_n` of Eq. 1 on the stacked maps (B, H, W, n): output i is a `same`-padded convolution of maps `[lo, hi)`.

    The n convolutions run on 2x4 blocks, in the form that executes the
    fewest of the zeros between maps that the assembled kernel
    (`assemble_attention_kernel`) holds:

    - when each output sees at most half of the maps (BANet-Markov, the local
      context), one grouped convolution with a group per output
      (`windowed_convolution`);
    - when two convolutions, each for a run of outputs and the maps they see,
      execute fewer map pairs than one (`attention_parts`: the forward and
      backward attention), those two (`split_convolution`);
    - otherwise one dense convolution (`conv_same_on_blocks`).
    """
    kernels = [tf.cast(kernel, dtype) for kernel in kernels]
    bias = tf.cast(tf.concat(biases, axis=0), dtype)
    rows, columns = block_shape(ATTENTION_BLOCK)
    _, h, w, n = maps.shape
    if h is not None and w is not None and not h % rows and not w % columns:
        if 2 * attention_windows(ranges, n)[0] <= n:
            return windowed_convolution(maps, kernels, bias, ranges)
        parts = attention_parts(ranges)
        if len(parts) > 1:
            return split_convolution(maps, kernels, bias, ranges, parts)
    return conv_same_on_blocks(maps, assemble_attention_kernel(kernels, ranges, dtype), bias)


def grouped_conv_same(x, kernel, groups: int):
    """`SAME` stride-1 convolution of `x` (B, H, W, C) with a grouped kernel (kh, kw, C / groups, C_out).

    Output channels `[g * C_out / groups, (g + 1) * C_out / groups)` see input
    channels `[g * C / groups, (g + 1) * C / groups)` only. TensorFlow runs the
    grouped convolution forward on a CPU but has no CPU gradient for it, so
    the gradient is that of the same convolution with the block-diagonal
    dense kernel (zeros between the groups), which is the same function.
    """
    kh, kw, c_group, c_out = (int(d) for d in kernel.shape)
    mask = np.kron(np.eye(groups, dtype="float32"), np.ones((c_group, c_out // groups), "float32"))

    @tf.custom_gradient
    def convolve(x, kernel):
        def gradient(dy):
            # The dense kernel holds group g's kernel at input channels [g * c_group, (g + 1) * c_group).
            dense = tf.tile(kernel, [1, 1, groups, 1]) * tf.constant(mask, kernel.dtype)
            dx = tf.nn.conv2d_transpose(dy, dense, tf.shape(x), 1, "SAME")
            d_dense = tf.raw_ops.Conv2DBackpropFilter(input=x, filter_sizes=tf.shape(dense), out_backprop=dy,
                                                      strides=[1, 1, 1, 1], padding="SAME")
            # Back through the mask and the tile: the groups' rows of the dense kernel's gradient, summed.
            d_kernel = tf.reduce_sum(tf.reshape(d_dense * mask, [kh, kw, groups, c_group, c_out]), axis=2)
            return dx, d_kernel

        return tf.nn.conv2d(x, kernel, 1, "SAME"), gradient

    return convolve(x, kernel)


def planes_to_blocks(planes, h: int, w: int, block=ATTENTION_BLOCK):
    """(B, m, H*W) planes to (B, H/p, W/q, m*p*q) blocks, map by map; sub-pixel `(a, c)` is `a * q + c` of its map's.

    One transpose, of (m, H/p, p, W/q, q) to (H/p, W/q, m, p, q): under
    LiteRT (int8, five planes at 192x608) 0.16 ms, against 0.47 ms for a
    `space_to_depth` of each plane and a transpose that puts the maps side by
    side.
    """
    rows, columns = block_shape(block)
    m = planes.shape[1]
    blocks = tf.transpose(tf.reshape(planes, [-1, m, h // rows, rows, w // columns, columns]), [0, 2, 4, 1, 3, 5])
    return tf.reshape(blocks, [-1, h // rows, w // columns, m * rows * columns])


def blocks_to_planes(blocks, h: int, w: int, block=ATTENTION_BLOCK):
    """The inverse of `planes_to_blocks`."""
    rows, columns = block_shape(block)
    m = blocks.shape[-1] // (rows * columns)
    planes = tf.transpose(tf.reshape(blocks, [-1, h // rows, w // columns, m, rows, columns]), [0, 3, 1, 4, 2, 5])
    return tf.reshape(planes, [-1, m, h * w])


def planes_block_kernel(kernel, block=ATTENTION_BLOCK):
    """The kernel of `kernel`'s (k, k, m_in, m_out) convolution on `planes_to_blocks` blocks (exact zeros elsewhere)."""
    rows, columns = block_shape(block)
    sub = rows * columns
    _, _, m_in, m_out = (int(d) for d in kernel.shape)
    kernel = block_kernel(kernel, (rows, columns))  # channel: _block_channel(a, c) * maps + map
    kh, kw = int(kernel.shape[0]), int(kernel.shape[1])
    order = [_block_channel(a, c, rows) for a in range(rows) for c in range(columns)]
    kernel = tf.reshape(kernel, [kh, kw, sub, m_in, sub, m_out])
    kernel = tf.transpose(tf.gather(tf.gather(kernel, order, axis=2), order, axis=4), [0, 1, 3, 2, 5, 4])
    return tf.reshape(kernel, [kh, kw, m_in * sub, m_out * sub])


def windowed_convolution(maps, kernels, bias, ranges, block=ATTENTION_BLOCK):
    """n convolutions on the n stacked maps (B, H, W, n), convolution i (kernel (k, k, hi - lo, 1)) on maps `[lo, hi)`.

    One grouped convolution with a group per output, on blocks
    (`planes_to_blocks`) ordered window by window: output i's group holds
    the `p x q` sub-pixels of the w maps of its window (`attention_windows`),
    and its kernel is its own, zero-padded to the window. The maps go there as
    planes (`to_planes`), the windows' planes are gathered (none when
    window i is map i), and one transpose makes the blocks; the way back is
    the same. H and W must divide by the block's sides; `bias` holds the n
    biases.

    Under LiteRT (2 threads, int8, five maps at 192x608), the local context
    (one map per window) takes 3.9 ms, against 9.5 ms for the dense 5-map
    convolution with a diagonal kernel on the same blocks; BANet-Markov's
    attention (two maps per window) takes 6.2 ms.
    """
    rows, columns = block_shape(block)
    _, h, w, n = maps.shape
    width, starts = attention_windows(ranges, n)
    kernel = tf.concat([planes_block_kernel(tf.pad(kernel, [[0, 0], [0, 0], [lo - start, start + width - hi], [0, 0]]),
                                            block)
                        for kernel, (lo, hi), start in zip(kernels, ranges, starts, strict=True)], axis=3)
    planes = to_planes(maps)
    windows = [start + j for start in starts for j in range(width)]
    if windows != list(range(n)):
        planes = tf.gather(planes, windows, axis=1)
    out = grouped_conv_same(planes_to_blocks(planes, h, w, block), kernel, n) + tf.repeat(bias, rows * columns)
    return from_planes(blocks_to_planes(out, h, w, block), h, w)


def split_convolution(maps, kernels, bias, ranges, parts, block=ATTENTION_BLOCK):
    """n convolutions on the n stacked maps (B, H, W, n) as one dense convolution per part of the outputs.

    The parts are `attention_parts`.

    Part `[t0, t1)` convolves the planes (`to_planes`) of the maps its
    outputs see, a contiguous slice, on blocks (`planes_to_blocks`); the
    parts' output planes are concatenated. H and W must divide by the
    block's sides; `bias` holds the n biases. Under LiteRT (2 threads, int8,
    five maps at 192x608) the forward attention takes 8.6 ms this way,
    against 9.5 ms as one 5 -> 5 convolution.
    """
    rows, columns = block_shape(block)
    _, h, w, _ = maps.shape
    planes = to_planes(maps)
    outputs = []
    for t0, t1 in parts:
        lo, hi = _span(ranges[t0:t1])
        kernel = assemble_attention_kernel(kernels[t0:t1], [(a - lo, b - lo) for a, b in ranges[t0:t1]],
                                           kernels[0].dtype, maps=hi - lo)
        out = tf.nn.conv2d(planes_to_blocks(planes[:, lo:hi], h, w, block), planes_block_kernel(kernel, block), 1,
                           "SAME")
        outputs.append(blocks_to_planes(out + tf.repeat(bias[t0:t1], rows * columns), h, w, block))
    return from_planes(tf.concat(outputs, axis=1), h, w)


@keras.saving.register_keras_serializable(package=PACKAGE)
class DirectionalAttention(keras.layers.Layer):
    """The forward or backward attention maps `a_1..a_n` of Eq. 1, as one or two convolutions.

    Each `a_i` is a `k x k` convolution (k = 9) over its own subset of the
    maps `s_1..s_n` (`attention_inputs`), with its own kernel and bias: the
    paper's parameters exactly. The n small convolutions run as one or two
    multi-map convolutions on 2x4 blocks whose kernels are assembled from
    theirs, with exact zeros where `a_i` may not look
    (`directional_attention`): the same function, at a fraction of the
    cost, as five one-channel-output 9x9 convolutions are dominated by
    per-op overhead and memory traffic on a CPU. After export each assembled
    kernel is one constant.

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

    def convolve(self, inputs, kernels, biases):
        """The n convolutions with these kernels and biases (the tf_keras twin passes its own)."""
        return directional_attention(inputs, kernels, biases, self.ranges, self.compute_dtype)

    def call(self, inputs):
        return self.convolve(inputs, self.kernels, self.biases)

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
    run as one grouped convolution on blocks, a group per map
    (`windowed_convolution`). Under LiteRT that is several times faster than
    a depthwise convolution on few channels (which does not fill a SIMD
    vector), n separate ones, or one dense convolution with a kernel
    diagonal in the maps.

    Args:
        kernel_size: The side of each kernel (9 in the paper).
    """
