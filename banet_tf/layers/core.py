"""The preprocessing, the D2S modules' layers and Eq. 2-3's softmax and fusion (`banet_tf.layers`)."""

from __future__ import annotations

import keras
import tensorflow as tf

from banet_tf.fast import integer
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


def active_fold(layer, training):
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
        if fold := active_fold(self, training):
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
        if fold := active_fold(self, training):
            scale, offset = fold.affine(cells.dtype)
            cells = cells * scale + offset
        return upsample_bilinear(cells, self.factor)

    def compute_output_shape(self, input_shape):
        n, h, w, c = input_shape
        f = self.factor
        return n, None if h is None else h * f, None if w is None else w * f, c

    def get_config(self):
        return {**super().get_config(), "factor": self.factor}
