"""The few layers BANet needs that Keras does not ship.

Everything else in the model is a stock Keras layer, so that a saved model
loads in Keras' safe mode and converts to builtin TFLite ops. Importing this
module registers the layers (`banet_tf.models.estimator` registers them and
the model class; `banet_tf.load_model` does it for you).
"""

from __future__ import annotations

import keras
import tensorflow as tf

from banet_tf.fast import integer
from banet_tf.fast.blocks import (
    ATTENTION_BLOCK,
    block_convolution,
    block_shape,
    directional_attention,
)
from banet_tf.fast.planes import (
    add_maps,
    average_pool_planes,
    batchnorm_as_depthwise,
    batchnorm_on_planes,
    fuse_attention,
    inference_affine,
    softmax_over_maps,
    upsample_bilinear,
)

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
        """`(x / 255 - mean) / std` (torch), BGR `x - mean` (caffe) or `x / 127.5 - 1` (tf)."""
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
        """The D2S step of Section III-A: `stride^2` channels to one map at full resolution."""
        if self.block_size == 1:
            return inputs
        return integer.depth_to_space(inputs, self.block_size)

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


@keras.saving.register_keras_serializable(package=PACKAGE)
class MapSoftmax(keras.layers.Layer):
    """Eq. 2's softmax over the N maps of (B, H, W, N) logits (`softmax_over_maps`)."""

    def call(self, logits):
        """Eq. 2: `A_i = exp(l_i) / sum_j exp(l_j)` per pixel; on planes (tests/test_planes.py), or as one
        softmax over the last axis for the integer-only file (`banet_tf.fast.integer`)."""
        return tf.nn.softmax(logits, axis=-1) if integer.active() else softmax_over_maps(logits)

    def compute_output_shape(self, input_shape):
        return input_shape


@keras.saving.register_keras_serializable(package=PACKAGE)
class AttentionFusion(keras.layers.Layer):
    """The paper's Eq. 3 before the sigmoid: `D_u = sum_i A_i * f_i` per pixel.

    Called on `[A, F]`, two (B, H, W, N) tensors: the softmax attention
    weights and the N stage-wise feature maps. Returns (B, H, W, 1).
    """

    def call(self, inputs):
        """Eq. 3 before the sigmoid: `sum_i A_i * f_i` per pixel; on planes (tests/test_planes.py)."""
        return fuse_attention(*inputs)

    def compute_output_shape(self, input_shape):
        attention_shape, features_shape = input_shape
        if tuple(attention_shape) != tuple(features_shape):
            raise ValueError(
                "AttentionFusion needs attention and features of the same shape. "
                f"Received: {attention_shape} and {features_shape}"
            )
        return (*attention_shape[:-1], 1)


class OutputBatchNormFold:
    """A D2S module's output BN (`MapBatchNormalization`), folded into a layer around it by the export.

    `banet_tf.deploy.fold` gives one to each layer that takes a share of the
    BN's inference affine map `x * s + o` (one `s` and `o` per map); the
    layer reads `s` and `o` from the BN's variables on each call
    (`affine`), so the folded model computes what the BN's current weights
    say. Not a layer: the layers holding it do not take the BN's weights as
    theirs. Folds apply where the BN computes its inference map: in
    inference, and in training for a frozen BN.

    Args:
        batchnorm: The BN layer.
        map_index: For a stage convolution, the map it makes (its `s` scales
            the kernel).
    """

    def __init__(self, batchnorm, map_index=None):
        self.batchnorm, self.map_index = batchnorm, map_index

    def affine(self, dtype):
        """`(s, o)`, one per map, in `dtype`."""
        return inference_affine(self.batchnorm, dtype)

    def map_scale(self, dtype):
        """`s` of the map `map_index`."""
        return self.affine(dtype)[0][self.map_index]


def _fold(layer, training):
    """`layer.output_bn_fold` where its BN computes its inference map (a frozen BN does in training too);
    None where the BN normalises with the batch's statistics, or where none was given."""
    fold = getattr(layer, "output_bn_fold", None)
    return None if fold is None or (training and fold.batchnorm.trainable) else fold


@keras.saving.register_keras_serializable(package=PACKAGE)
class MapAddition(keras.layers.Layer):
    """The sum of (B, H, W, N) map stacks of one shape, computed on planes (`add_maps`).

    The same function as `keras.layers.Add`. Under LiteRT the converter
    cancels each transpose to planes against a transpose from planes that
    produced the stack (`banet_tf.models.head.concatenate_maps`, BANet-Local's
    context), so the D2S modules' last steps run on the planes that the
    stacking made and that the attention takes: in int8 the only transpose
    left between them is the global context's.
    """

    def call(self, inputs):
        """`sum_k x_k`, stack by stack; on planes (tests/test_planes.py)."""
        return add_maps(inputs)

    def compute_output_shape(self, input_shape):
        if len({tuple(shape) for shape in input_shape}) != 1:
            raise ValueError(f"MapAddition needs stacks of one shape. Received: {input_shape}")
        return input_shape[0]


class _AffineInferenceBatchNormalization(keras.layers.BatchNormalization):
    """BatchNormalization whose inference, on (B, H, W, C) inputs and the last axis, is `_affine_inference`.

    Training, masks, renormalisation and other axes or ranks take the stock
    call; the weights, and so the parameter counts and saved files, are a
    stock BN's.
    """

    def call(self, inputs, training=None, mask=None):
        if (training and self.trainable) or mask is not None or self.renorm or len(inputs.shape) != 4 \
                or self.axis not in (-1, 3):
            return super().call(inputs, training=training, mask=mask)
        return tf.cast(self._affine_inference(inputs), self.compute_dtype)

    def _affine_inference(self, inputs):
        raise NotImplementedError


@keras.saving.register_keras_serializable(package=PACKAGE)
class MapBatchNormalization(_AffineInferenceBatchNormalization):
    """BatchNormalization over the last axis of (B, H, W, N) maps whose inference runs on their planes.

    Training is BatchNormalization's own (batch statistics, moving
    averages). In inference the same per-map affine map,
    `x * s + (beta - mean * s)` with `s = gamma / sqrt(var + eps)`, is
    applied to the N planes (`to_planes`; `batchnorm_on_planes`): a scale
    and an offset per plane. Under LiteRT the transpose to planes cancels the
    one that `MapAddition` ends with, as the attention's cancels the one this
    ends with; the MUL and the ADD fuse the ReLU after them.

    Where the export folds the BN into the layers before it
    (`banet_tf.deploy.fold`, `folded`), its inference is the identity.
    """

    folded = False

    def _affine_inference(self, inputs):
        """`x * s + (beta - mean * s)` per map on planes (tests/test_planes.py); `x` once folded."""
        if self.folded:
            return inputs
        return batchnorm_on_planes(self, inputs)


@keras.saving.register_keras_serializable(package=PACKAGE)
class StageBatchNormalization(_AffineInferenceBatchNormalization):
    """BatchNormalization of a backbone stage (last axis) whose inference is a 1x1 depthwise convolution.

    Training is BatchNormalization's own. In inference the same per-channel
    affine map, `x * s + (beta - mean * s)` with `s = gamma / sqrt(var + eps)`,
    is computed as a 1x1 depthwise convolution with bias: the converter makes
    that one DEPTHWISE_CONV_2D with the ReLU after it fused, where a stock
    BN becomes a MUL and an ADD, two passes over a map of many channels (the
    D2S modules' stage-1 BNs run on 96 x 304 x 96 at 192x608, three roles
    each). The weights, and so the parameter counts and saved files, are a
    stock BN's.
    """

    def _affine_inference(self, inputs):
        """`x * s + (beta - mean * s)` as a 1x1 depthwise convolution (tests/test_fast_head.py)."""
        return batchnorm_as_depthwise(self, inputs)


@keras.saving.register_keras_serializable(package=PACKAGE)
class ContextPooling(keras.layers.Layer):
    """`AveragePooling2D(pool)` of (B, H, W, N) maps, computed as two matrix products (`average_pool_planes`).

    The global context's pooling of the full-resolution maps into their
    cells: the same function, with no weights. With an output BN folded
    (`OutputBatchNormFold`) its maps come scaled by the BN's `s`, and the
    cells are divided by it (by nothing where `s` is 0).

    Args:
        pool: The side of a cell (32); H and W must divide by it.
    """

    def __init__(self, pool, **kwargs):
        super().__init__(**kwargs)
        if not isinstance(pool, int) or pool < 1:
            raise ValueError(f"pool must be a positive int. Received: pool={pool!r}")
        self.pool = pool
        self.output_bn_fold = None

    def call(self, inputs, training=None):
        """The mean of each `pool x pool` cell of each map (tests/test_planes.py)."""
        cells = average_pool_planes(tf.cast(inputs, self.compute_dtype), self.pool)
        if fold := _fold(self, training):
            scale, _ = fold.affine(cells.dtype)
            cells = cells * tf.math.divide_no_nan(tf.ones_like(scale), scale)
        return cells

    def compute_output_shape(self, input_shape):
        n, h, w, c = input_shape
        p = self.pool
        return n, None if h is None else h // p, None if w is None else w // p, c

    def get_config(self):
        return {**super().get_config(), "pool": self.pool}


@keras.saving.register_keras_serializable(package=PACKAGE)
class ContextUpsampling(keras.layers.Layer):
    """`UpSampling2D(factor, interpolation="bilinear")` of (B, h, w, N) maps, computed as two matrix products.

    The global context's upsampling of its pooled cells back to full
    resolution (`upsample_bilinear_to_planes`): the same function, with no
    weights. The maps come out of the products as planes, and go back to
    (B, H, W, N) by the transpose that the map addition after them cancels
    (`MapAddition`), so under LiteRT the upsampled maps are never transposed.
    With an output BN folded (`OutputBatchNormFold`) its affine map
    `c * s + o` is applied to the cells before the upsampling, whose weights
    sum to one: the upsampled `context * s + o`.

    Args:
        factor: The upsampling factor (the pool size, 32).
    """

    def __init__(self, factor, **kwargs):
        super().__init__(**kwargs)
        if not isinstance(factor, int) or factor < 1:
            raise ValueError(f"factor must be a positive int. Received: factor={factor!r}")
        self.factor = factor
        self.output_bn_fold = None

    def call(self, inputs, training=None):
        """Bilinear upsampling by `factor`, half-pixel centres, as Keras' UpSampling2D (tests/test_planes.py)."""
        cells = tf.cast(inputs, self.compute_dtype)
        if fold := _fold(self, training):
            scale, offset = fold.affine(cells.dtype)
            cells = cells * scale + offset
        return upsample_bilinear(cells, self.factor)

    def compute_output_shape(self, input_shape):
        n, h, w, c = input_shape
        f = self.factor
        return n, None if h is None else h * f, None if w is None else w * f, c

    def get_config(self):
        return {**super().get_config(), "factor": self.factor}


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
        fold = _fold(self, training)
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
        if fold := _fold(self, training):
            scale, offset = fold.affine(self.compute_dtype)
            biases = [scale[i] * tf.cast(bias, self.compute_dtype) + offset[i] for i, bias in enumerate(biases)]
        return self.convolve(inputs, self.kernels, biases)
