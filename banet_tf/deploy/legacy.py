"""The BANet layers in tf_keras: twins of `banet_tf.layers` that run the very same functions, with the same
weights in the same order.

tensorflow-model-optimization (QAT) accepts only tf_keras models; `banet_tf.deploy.qat.rewrite.to_tf_keras`
rebuilds a Keras 3 BANet from these twins and the stock tf_keras layers.

Import this module only in a process meant for tf_keras (QAT runs in its own; see `banet_tf.deploy.qat`).
"""

from __future__ import annotations

import tensorflow as tf
import tf_keras

from banet_tf import layers as banet_layers
from banet_tf.fast import blocks, planes


class ImagePreprocessing(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.ImagePreprocessing`."""

    def __init__(self, mode="torch", **kwargs):
        super().__init__(**kwargs)
        self.mode = mode

    def call(self, images):
        return banet_layers.preprocess_images(images, self.mode, self.compute_dtype)

    def get_config(self):
        return {**super().get_config(), "mode": self.mode}


class DepthToSpace(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.DepthToSpace`."""

    def __init__(self, block_size, **kwargs):
        super().__init__(**kwargs)
        self.block_size = block_size

    def call(self, inputs):
        return inputs if self.block_size == 1 else tf.nn.depth_to_space(inputs, self.block_size)

    def get_config(self):
        return {**super().get_config(), "block_size": self.block_size}


class MapSoftmax(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.MapSoftmax`."""

    def call(self, logits):
        return planes.softmax_over_maps(logits)


class _AffineInferenceBatchNormalization(tf_keras.layers.BatchNormalization):
    """tf_keras twin of `banet_tf.layers._AffineInferenceBatchNormalization`."""

    def call(self, inputs, training=None):
        # tf_keras' own reading of `training` (the learning phase; False for a frozen layer).
        if self._get_training_value(training) is not False:
            return super().call(inputs, training=training)
        return tf.cast(self._affine_inference(inputs), self.compute_dtype)

    def _affine_inference(self, inputs):
        raise NotImplementedError


class MapBatchNormalization(_AffineInferenceBatchNormalization):
    """tf_keras twin of `banet_tf.layers.MapBatchNormalization`: its inference runs on planes alike."""

    def _affine_inference(self, inputs):
        return planes.batchnorm_on_planes(self, inputs)


class StageBatchNormalization(_AffineInferenceBatchNormalization):
    """tf_keras twin of `banet_tf.layers.StageBatchNormalization`: its inference is a 1x1 depthwise conv alike."""

    def _affine_inference(self, inputs):
        return planes.batchnorm_as_depthwise(self, inputs)


class BlockConvolution(tf_keras.layers.Conv2D):
    """tf_keras twin of `banet_tf.layers.BlockConvolution`: the same weights, computed on the same blocks.

    For QAT a plain one (a `(1, 1)` block) becomes a stock Conv2D instead
    (`qat.rewrite.QAT_STOCK`), the layer tfmot's registry quantizes; one on blocks stays
    this twin, whose output `banet_tf.deploy.qat.schemes` fake-quantizes as
    tfmot does a Conv2D's, its block kernel left for the converter.
    """

    def __init__(self, filters, kernel_size, block=banet_layers.FUSION_BLOCK, **kwargs):
        super().__init__(filters, kernel_size, **kwargs)
        self.block = blocks.block_shape(block)

    def call(self, inputs):
        return blocks.block_convolution(self, inputs)

    def get_config(self):
        return {**super().get_config(), "block": list(self.block)}


class ContextPooling(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.ContextPooling` (QAT takes stock layers of the same products)."""

    def __init__(self, pool, **kwargs):
        super().__init__(**kwargs)
        self.pool = pool

    def call(self, inputs):
        return planes.average_pool_planes(inputs, self.pool)

    def get_config(self):
        return {**super().get_config(), "pool": self.pool}


class ContextUpsampling(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.ContextUpsampling` (QAT takes stock layers of the same products)."""

    def __init__(self, factor, **kwargs):
        super().__init__(**kwargs)
        self.factor = factor

    def call(self, inputs):
        return planes.upsample_bilinear(inputs, self.factor)

    def get_config(self):
        return {**super().get_config(), "factor": self.factor}


class MapAddition(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.MapAddition`."""

    def call(self, inputs):
        return planes.add_maps(inputs)


class AttentionFusion(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.AttentionFusion`."""

    def call(self, inputs):
        return planes.fuse_attention(*inputs)


class DirectionalAttention(tf_keras.layers.Layer):
    """tf_keras twin of `banet_tf.layers.DirectionalAttention`: the same n kernels and biases, in the same order.

    The kernels live in attributes `kernel_1..kernel_n` (and `bias_1..`), so
    that a QuantizeConfig can replace each with its fake-quantized value.
    """

    def __init__(self, direction, markov=False, kernel_size=9, block=blocks.ATTENTION_BLOCK, grouped=True, split=True,
                 **kwargs):
        super().__init__(**kwargs)
        self.direction, self.markov, self.kernel_size = direction, bool(markov), kernel_size
        self.block, self.grouped, self.split = blocks.block_shape(block), bool(grouped), bool(split)

    def input_ranges(self, n: int) -> list[tuple[int, int]]:
        return [banet_layers.attention_inputs(n, i, self.direction, self.markov) for i in range(n)]

    def build(self, input_shape):
        n, k = int(input_shape[-1]), self.kernel_size
        self.ranges = self.input_ranges(n)
        for i, (lo, hi) in enumerate(self.ranges, start=1):
            setattr(self, f"kernel_{i}", self.add_weight(f"kernel_{i}", (k, k, hi - lo, 1)))
        for i in range(1, n + 1):
            setattr(self, f"bias_{i}", self.add_weight(f"bias_{i}", (1,), initializer="zeros"))
        super().build(input_shape)

    def call(self, inputs):
        n = len(self.ranges)
        kernels = [getattr(self, f"kernel_{i}") for i in range(1, n + 1)]
        biases = [getattr(self, f"bias_{i}") for i in range(1, n + 1)]
        return self.convolve(inputs, kernels, biases)

    def convolve(self, inputs, kernels, biases):
        return blocks.directional_attention(inputs, kernels, biases, self.ranges, self.compute_dtype, self.block,
                                            self.grouped, self.split)

    def get_config(self):
        return {**super().get_config(), "direction": self.direction, "markov": self.markov,
                "kernel_size": self.kernel_size, "block": list(self.block), "grouped": self.grouped,
                "split": self.split}


class MapwiseConvolution(banet_layers.MapwiseInputs, DirectionalAttention):
    """tf_keras twin of `banet_tf.layers.MapwiseConvolution`: kernel i sees map i only."""


CUSTOM_LAYERS = {cls.__name__: cls for cls in (ImagePreprocessing, DepthToSpace, MapSoftmax, MapBatchNormalization,
                                                StageBatchNormalization, BlockConvolution, ContextPooling,
                                                ContextUpsampling,
                                                MapAddition,
                                                AttentionFusion, DirectionalAttention, MapwiseConvolution)}
