"""The fake-quantization of BANet's tf_keras twin: tfmot's 8-bit scheme, made to match what the converter writes.

Depthwise kernels per output channel (`DepthwiseWeightsQuantizer`), the
float tail without fake-quantization, the stage convolutions whose maps stay
float with their weights fake-quantized only (`WeightsOnlyQuantizeConfig`),
and the kernels of the attention and of the convolutions on blocks left for
the converter to fold (`_config_for`).
"""

from __future__ import annotations

import re

import tensorflow as tf
import tensorflow_model_optimization as tfmot
import tf_keras

from banet_tf import internals
from banet_tf.deploy import legacy
from banet_tf.models.names import INT8_FLOAT_LAYERS

quantize = tfmot.quantization.keras
MovingAverageQuantizer = quantize.quantizers.MovingAverageQuantizer
LastValueQuantizer = quantize.quantizers.LastValueQuantizer

# Layers left float (no fake-quantization), so that the converter keeps their ops in float32: the
# same float tail as post-training int8.
FLOAT_LAYERS = INT8_FLOAT_LAYERS


class OutputQuantizeConfig(quantize.QuantizeConfig):
    """No weights; the output is fake-quantized per tensor (moving-average range)."""

    def get_weights_and_quantizers(self, layer):
        return []

    def get_activations_and_quantizers(self, layer):
        return []

    def set_quantize_weights(self, layer, quantize_weights):
        pass

    def set_quantize_activations(self, layer, quantize_activations):
        pass

    def get_output_quantizers(self, layer):
        return [MovingAverageQuantizer(num_bits=8, per_axis=False, symmetric=False, narrow_range=False)]

    def get_config(self):
        return {}


class NoQuantizeConfig(OutputQuantizeConfig):
    """Nothing fake-quantized.

    For the float tail this keeps the layer's ops float. For the layers whose
    int8 kernels need the input's scale on their output anyway (depth-to-space,
    average pooling, bilinear upsampling: each stays within its input's range),
    the converter carries the input's quantization through, where an output
    range of their own would cost a requantization of a full-resolution map.
    """

    def get_output_quantizers(self, layer):
        return []


class WeightsOnlyQuantizeConfig(OutputQuantizeConfig):
    """The kernel fake-quantized per output channel, as the converter quantizes it; the output left float.

    For a convolution whose every consumer stays float: with its output
    fake-quantized, the converter would carry that int8 scale on through the
    float layers' scale-preserving ops (depth-to-space, reshape) up to their
    concatenation, and quantize the concatenation at one input's scale,
    clipping the others; the float model the fine-tune saw has no such clip.
    """

    def get_weights_and_quantizers(self, layer):
        return [(layer.kernel, LastValueQuantizer(num_bits=8, per_axis=True, symmetric=True, narrow_range=True))]

    def set_quantize_weights(self, layer, quantize_weights):
        layer.kernel = quantize_weights[0]

    def get_output_quantizers(self, layer):
        return []


class DepthwiseWeightsQuantizer(LastValueQuantizer):
    """A depthwise kernel fake-quantized per output channel, as the converter quantizes it.

    tfmot's default depthwise quantizer takes its per-axis ranges on the
    kernel's last axis, the depth multiplier (1), so it fake-quantizes the
    whole kernel with one range (tensorflow/model-optimization#808), while
    the converter quantizes a DEPTHWISE_CONV_2D kernel per output channel.
    The fine-tune would then learn to correct an error that the deployed
    model does not have: with a BN rewritten as a 1x1 depthwise convolution,
    whose per-channel scales span orders of magnitude, that error is large.
    Output channel c * multiplier + m is kernel[..., c, m], as in the
    converter's layout.
    """

    def __init__(self):
        super().__init__(num_bits=8, per_axis=True, symmetric=True, narrow_range=True)

    def build(self, tensor_shape, name, layer):
        channels = int(tensor_shape[-2]) * int(tensor_shape[-1])
        return {f"{end}_var": layer.add_weight(f"{name}_{end}", shape=(channels,), trainable=False,
                                               initializer=tf_keras.initializers.Constant(bound))
                for end, bound in (("min", -6.0), ("max", 6.0))}

    def __call__(self, inputs, training, weights, **kwargs):
        flat = tf.reshape(inputs, [*inputs.shape[:-2], 1, -1])  # (kh, kw, 1, channels x multiplier)
        return tf.reshape(super().__call__(flat, training, weights, **kwargs), tf.shape(inputs))


class QuantizeRegistry(quantize.default_8bit.Default8BitQuantizeRegistry):
    """tfmot's default 8-bit registry, with depthwise kernels per output channel (`DepthwiseWeightsQuantizer`)."""

    def get_quantize_config(self, layer):
        config = super().get_quantize_config(layer)
        if isinstance(layer, tf_keras.layers.DepthwiseConv2D):
            config.weight_quantizer = DepthwiseWeightsQuantizer()
        return config


class QuantizeScheme(quantize.default_8bit.Default8BitQuantizeScheme):
    """tfmot's default 8-bit scheme with `QuantizeRegistry`."""

    def get_quantize_registry(self):
        return QuantizeRegistry()


SCALE_PRESERVING = (legacy.DepthToSpace, tf_keras.layers.AveragePooling2D, tf_keras.layers.UpSampling2D)


def quantize_configs() -> dict:
    """Custom objects for `quantize_scope`: the configs and the BANet layers."""
    return {**legacy.CUSTOM_LAYERS, "OutputQuantizeConfig": OutputQuantizeConfig,
            "NoQuantizeConfig": NoQuantizeConfig,
            "WeightsOnlyQuantizeConfig": WeightsOnlyQuantizeConfig}


def _config_for(layer, float_layers=None):
    """The QuantizeConfig of a layer that tfmot's default registry does not cover (None: tfmot's own).

    `float_layers` (a regular expression on layer names, or None) adds the
    layers that the post-training int8 export kept float (its float-layer
    selection): no fake-quantization, so that they stay float alike, but
    where such a layer feeds a quantized one, its output is fake-quantized,
    as the int8 model quantizes it there.
    """
    def is_float(name):
        return bool(float_layers and re.fullmatch(float_layers, name)) or name in FLOAT_LAYERS

    consumers = internals.tf_keras_consumers(layer)
    feeds_int8 = any(not is_float(c.name) for c in consumers)
    if float_layers and re.fullmatch(float_layers, layer.name):
        return OutputQuantizeConfig() if feeds_int8 else NoQuantizeConfig()
    # A convolution whose consumers the selection keeps float (a stage's, before the map stacks); not one
    # before the float tail alone (the fusion), which post-training int8 computes in int8 and dequantizes.
    float_output = bool(float_layers and consumers and all(re.fullmatch(float_layers, c.name) for c in consumers))
    if isinstance(layer, legacy.BlockConvolution):
        # On blocks (a plain one is a stock Conv2D): the kernel without fake-quantization, as the
        # attention's, for the converter to quantize the constant block kernel per output channel (a
        # fake-quantized kernel before the block kernel's assembly does not convert); the output as tfmot
        # quantizes a Conv2D's, or float.
        return NoQuantizeConfig() if float_output else OutputQuantizeConfig()
    if float_output and isinstance(layer, tf_keras.layers.Conv2D) \
            and not isinstance(layer, tf_keras.layers.DepthwiseConv2D):
        return WeightsOnlyQuantizeConfig()
    if layer.name in FLOAT_LAYERS or isinstance(layer, SCALE_PRESERVING):
        return NoQuantizeConfig()
    if isinstance(layer, legacy.DirectionalAttention):
        # Kernels without fake-quantization: the converter then folds the n kernels into the constant
        # block kernels of the fast form and quantizes those per output channel, as for post-training
        # int8. Fake-quantized, each kernel would be an int8 tensor of its own scale, assembled at run
        # time by concatenations that requantize (and clip) all of them to one scale.
        return OutputQuantizeConfig()
    if isinstance(layer, legacy.MapAddition):  # as tfmot quantizes Add; before a ReLU (a folded output BN's
        # module), as tfmot quantizes Add + ReLU: the ReLU's range only, so that the converter fuses the two
        if len(consumers) == 1 and isinstance(consumers[0], tf_keras.layers.ReLU):
            return NoQuantizeConfig()
        return OutputQuantizeConfig()
    return None


def quantize_model(tk_model: tf_keras.Model, float_layers: str | None = None) -> tf_keras.Model:
    """The tf_keras BANet with fake-quantization inserted (tfmot's default 8-bit scheme plus the configs above).

    `tk_model` comes from `rewrite.to_tf_keras(model, affine=True)`: its only
    BatchNormalization layers follow convolutions, which tfmot folds.
    `float_layers`: see `_config_for`.
    """
    def annotate(layer):
        if isinstance(layer, tf_keras.layers.InputLayer):
            return layer
        config = _config_for(tk_model.get_layer(layer.name), float_layers)
        if config is None:
            return quantize.quantize_annotate_layer(layer)
        return quantize.quantize_annotate_layer(layer, quantize_config=config)

    with quantize.quantize_scope(quantize_configs()):
        annotated = tf_keras.models.clone_model(tk_model, clone_function=annotate)
        annotated.set_weights(tk_model.get_weights())
        return quantize.quantize_apply(annotated, scheme=QuantizeScheme())
