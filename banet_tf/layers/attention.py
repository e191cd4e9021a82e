"""The attention's layers (Eq. 1) and the fusion's convolution, on blocks of pixels (`banet_tf.fast.blocks`).

`BlockConvolution` is Eq. 2's 3x3 fusion convolution; `DirectionalAttention` is Eq. 1's forward and backward
9x9 convolutions, each over the maps it may see (`attention_inputs`); `MapwiseConvolution` is BANet-Local's
context, one kernel per map. Registered with the rest of `banet_tf.layers`.
"""

from __future__ import annotations

import keras
import tensorflow as tf

from banet_tf.fast.blocks import ATTENTION_BLOCK, block_convolution, block_shape, directional_attention
from banet_tf.layers.core import PACKAGE, active_fold

# The fusion convolution runs on blocks of 1 row x 4 columns (`BlockConvolution`).
FUSION_BLOCK = (1, 4)


@keras.saving.register_keras_serializable(package=PACKAGE)
class BlockConvolution(keras.layers.Conv2D):
    """A stride-1 `same` Conv2D computed on blocks of pixels (`conv_same_on_blocks`): the same function.

    For a convolution with few output channels at high resolution (the
    attention fusion G of Eq. 2, 10 -> 5 maps, 3x3; the D2S modules' 1x1
    convolutions of the finest stages, 4 and 16 outputs) a CPU's GEMM
    kernels are mostly idle: five outputs fill a third of a SIMD row. On
    blocks of `1 x q` pixels the input is a reshape of the map (no data
    moves in NHWC), the convolution has q times the channels on 1/q of the
    pixels, and the kernel, assembled from this layer's own, is one constant
    after export. The weights are a stock Conv2D's; a `(1, 1)` block is the
    plain convolution. Which block runs fastest depends on the CPU, and the
    export times them (`banet_tf.deploy.forms`). A D2S module's stage
    convolution may hold its module's output BN (`OutputBatchNormFold`): the
    kernel is then scaled by `s` of the map it makes.

    Args:
        block: `(rows, columns)` of a block, or an int for a square one.
        **kwargs: Conv2D's; the kernel must be odd and square, with stride 1,
            `same` padding, no dilation and one group.
    """

    def __init__(self, filters, kernel_size, block=FUSION_BLOCK, **kwargs):
        super().__init__(filters, kernel_size, **kwargs)
        self.block = block_shape(block)
        self.output_bn_fold = None
        k = self.kernel_size
        if k[0] != k[1] or k[0] % 2 == 0 or self.strides != (1, 1) or self.padding != "same" \
                or self.dilation_rate != (1, 1) or self.groups != 1 or self.data_format != "channels_last":
            raise ValueError(f"BlockConvolution needs an odd square kernel, stride 1, 'same' padding, no dilation, "
                             f"one group and channels_last. Received: kernel_size={k}, strides={self.strides}, "
                             f"padding={self.padding!r}, dilation_rate={self.dilation_rate}, groups={self.groups}")

    def call(self, inputs, training=None):
        """`activation(conv2d(x, kernel, SAME) + bias)`, on blocks (tests/test_blocks.py)."""
        fold = active_fold(self, training)
        return block_convolution(self, inputs, fold.map_scale(self.compute_dtype) if fold else None)

    def get_config(self):
        return {**super().get_config(), "block": list(self.block)}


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


@keras.saving.register_keras_serializable(package=PACKAGE)
class DirectionalAttention(keras.layers.Layer):
    """The forward or backward attention maps `a_1..a_n` of Eq. 1, as one or two convolutions.

    Each `a_i` is a `k x k` convolution (k = 9) over its own subset of the
    maps `s_1..s_n` (`attention_inputs`), with its own kernel and bias: the
    paper's parameters exactly. The n small convolutions run as one or two
    multi-map convolutions on blocks of pixels (2x4 unless `block` says
    otherwise; the export keeps the block shape that runs faster,
    `banet_tf.deploy.forms`) whose kernels are assembled from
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
        block: `(rows, columns)` of the blocks the convolutions run on: how
            the layer computes, not what.
        grouped: Whether outputs that see few maps run as one grouped
            convolution (`directional_attention`); also how, not what.
        split: Whether the outputs run as two convolutions where that
            executes fewer MACs (`directional_attention`); how, not what.
    """

    def __init__(self, direction, markov=False, kernel_size=9, block=ATTENTION_BLOCK, grouped=True, split=True,
                 **kwargs):
        super().__init__(**kwargs)
        attention_inputs(1, 0, direction)  # validates the direction
        if not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be a positive odd int. Received: kernel_size={kernel_size!r}")
        self.direction, self.markov, self.kernel_size = direction, bool(markov), kernel_size
        self.block, self.grouped, self.split = block_shape(block), bool(grouped), bool(split)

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

    def convolve(self, inputs, kernels, biases):
        """The n convolutions with these kernels and biases (the tf_keras twin passes its own)."""
        return directional_attention(inputs, kernels, biases, self.ranges, self.compute_dtype, self.block,
                                     self.grouped, self.split)

    def call(self, inputs):
        """Eq. 1: `a_i = conv_9x9(s_lo..s_hi) + b_i`, each over its own maps; on blocks (tests/test_blocks.py)."""
        return self.convolve(inputs, self.kernels, self.biases)

    def macs_per_pixel(self) -> int:
        """Multiply-accumulates per output pixel of the n convolutions of the paper (zeros not counted)."""
        return sum(self.kernel_size**2 * (hi - lo) for lo, hi in self.ranges)

    def compute_output_shape(self, input_shape):
        return input_shape

    def get_config(self):
        return {**super().get_config(), "direction": self.direction, "markov": self.markov,
                "kernel_size": self.kernel_size, "block": list(self.block), "grouped": self.grouped,
                "split": self.split}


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

    def __init__(self, kernel_size=9, **kwargs):
        super().__init__(kernel_size=kernel_size, **kwargs)
        self.output_bn_fold = None

    def call(self, inputs, training=None):
        """The n one-map convolutions. With the D2S modules' output BN folded (`OutputBatchNormFold`) the maps
        come scaled by its `s`, and bias i is `s_i * b_i + o_i`: the BN of the local context."""
        biases = self.biases
        if fold := active_fold(self, training):
            scale, offset = fold.affine(self.compute_dtype)
            biases = [scale[i] * tf.cast(bias, self.compute_dtype) + offset[i] for i, bias in enumerate(biases)]
        return self.convolve(inputs, self.kernels, biases)
