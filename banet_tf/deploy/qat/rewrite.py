"""The Keras 3 BANet rewritten as one flat tf_keras model for QAT (tensorflow-model-optimization takes only
tf_keras models).

`to_tf_keras` rebuilds the model layer by layer: every stock layer from its own config, the BANet layers as
their tf_keras twins (`banet_tf.deploy.legacy`), the backbone inlined, every layer keeping its name, and the
weights copied by name. With `affine=True` it is QAT's graph: the per-pixel affine layers become 1x1
convolutions, the global context's pooling and upsampling become stock matrix products (`QAT_STOCK`,
`_context_products`), and the D2S modules' folded output BNs go into the layers around them (`_folded`).

Import this module only in a process meant for tf_keras (QAT runs in its own; see `banet_tf.deploy.qat`).
"""

from __future__ import annotations

import inspect

import keras
import numpy as np
import tensorflow as tf
import tf_keras

from banet_tf import internals
from banet_tf import layers as banet_layers
from banet_tf.deploy.legacy import (
    CUSTOM_LAYERS,
    BlockConvolution,
    StageBatchNormalization,
)
from banet_tf.errors import BanetError
from banet_tf.fast import planes

# For QAT (`to_tf_keras(affine=True)`): the twins that tfmot's registry would not know, as stock layers.
# Each as `(stock class, its config from the twin's)`; a BlockConvolution only where it computes plain
# (`_stock_for_qat`). The global context's pooling and upsampling become stock layers too, several each
# (`_context_products`).
QAT_STOCK = {
    BlockConvolution: (tf_keras.layers.Conv2D, lambda config: config),
    StageBatchNormalization: (tf_keras.layers.BatchNormalization, lambda config: config),
}


def _context_products(layer) -> list[tuple]:
    """QAT's stock layers for the global context's pooling or upsampling (`ContextPooling`, `ContextUpsampling`).

    The same matrix products on the maps' planes as the Keras 3 layers'
    (`banet_tf.fast.planes`), each a `Dense` with the matrix as its frozen
    kernel between `Permute`s: tfmot fake-quantizes each product's kernel and
    output, as the post-training converter quantizes the FULLY_CONNECTED ops
    the Keras 3 layers become, and the permutes of the maps cost nothing in
    int8 where the stacking's cancel them.
    """
    h, w, n = (int(d) for d in layer.input.shape[1:])
    name = layer.name
    layers = tf_keras.layers

    def product(i, matrix):
        dense = layers.Dense(matrix.shape[1], use_bias=False, name=f"{name}_product_{i}")
        dense.trainable = False
        return dense, [matrix.astype(np.float32)]

    def step(cls, *args, suffix):
        return cls(*args, name=f"{name}_{suffix}" if suffix else name), []

    if type(layer).__name__ == "ContextPooling":
        p = layer.pool
        cell = np.full((p, 1), 1.0 / p)
        # To planes as `planes.to_planes` (the transpose the converter cancels against the stacking's), then
        # (N, H, W) @ (W, w) over the columns, (N, w, H) @ (H, h) over the rows, and (h, w, N).
        return [step(layers.Reshape, (h * w, n), suffix="pixels"), step(layers.Permute, (2, 1), suffix="planes"),
                step(layers.Reshape, (n, h, w), suffix="maps"), product(1, np.kron(np.eye(w // p), cell)),
                step(layers.Permute, (1, 3, 2), suffix="transpose"), product(2, np.kron(np.eye(h // p), cell)),
                step(layers.Permute, (3, 2, 1), suffix=None)]
    f = layer.factor
    # (N, w, h) @ (h, H) along the rows, (N, H, w) @ (w, W) along the columns, then from planes as
    # `planes.from_planes` (the transpose the map addition cancels).
    return [step(layers.Permute, (3, 2, 1), suffix="cells"), product(1, planes.bilinear_matrix(h, f).T),
            step(layers.Permute, (1, 3, 2), suffix="transpose"), product(2, planes.bilinear_matrix(w, f).T),
            step(layers.Reshape, (n, h * f * w * f), suffix="planes"), step(layers.Permute, (2, 1), suffix="pixels"),
            step(layers.Reshape, (h * f, w * f, n), suffix=None)]


class TranslationError(BanetError, ValueError):
    """A layer of the Keras 3 model that has no tf_keras counterpart here."""


def _stock_for_qat(cls, config: dict) -> bool:
    """Whether QAT takes `QAT_STOCK`'s stock layer for a twin of this config: a BlockConvolution on blocks
    stays the twin, so that the QAT file computes the fusion and stage convolutions in the form that the
    post-training int8 export kept (`banet_tf.deploy.forms.qat_forms`)."""
    if cls is BlockConvolution:
        return tuple(config.get("block", (1, 1))) == (1, 1)
    return cls in QAT_STOCK


def _layer_config(layer, affine: bool = False) -> tuple[type, dict]:
    """The tf_keras class of a Keras 3 layer and the config arguments that class takes (`QAT_STOCK`'s with `affine`)."""
    name = type(layer).__name__
    cls = CUSTOM_LAYERS.get(name) or getattr(tf_keras.layers, name, None)
    if cls is None:
        raise TranslationError(f"layer {layer.name!r} ({name}) has no tf_keras counterpart")
    config = layer.get_config()
    if affine and _stock_for_qat(cls, config):
        cls, translate = QAT_STOCK[cls]
        config = translate(config)
    # A twin passes most of its arguments on to its stock base class: those count as taken too.
    accepted = {p for c in cls.__mro__ if "__init__" in vars(c) for p in inspect.signature(c.__init__).parameters}
    accepted = (accepted - {"args", "kwargs"}) | {"name", "trainable"}
    # Initializers, regularizers and constraints do not matter: the weights are copied.
    skip = ("_initializer", "_regularizer", "_constraint")
    kwargs = {k: v for k, v in config.items() if k in accepted and not k.endswith(skip) and k != "dtype"}
    if issubclass(cls, tf_keras.layers.BatchNormalization):
        # The op Keras 3 runs (tf.nn.batch_normalization), not the fused kernel: the same rounding.
        kwargs["fused"] = False
    policy = layer.dtype_policy.name
    if policy != "float32":
        raise TranslationError(f"layer {layer.name!r} computes in {policy}: QAT needs a float32 model")
    return cls, kwargs


def _affine_weights(layer) -> tuple[np.ndarray, np.ndarray] | None:
    """`(kernel, bias)` of the 1x1 (depthwise for BN) convolution that computes `layer` exactly, or None.

    Inference-mode BatchNormalization is `x * gamma / sqrt(var + eps) + beta - mean * gamma / sqrt(var + eps)`;
    `ImagePreprocessing` is a per-channel scale and shift, after a channel
    permutation in caffe mode. Both are read off the layer itself.
    """

    if isinstance(layer, keras.layers.BatchNormalization):
        weights = {w.path.split("/")[-1]: np.asarray(w.numpy(), np.float64) for w in layer.weights}
        channels = weights["moving_mean"].shape[0]
        scale, bias = planes.batchnorm_affine(weights.get("gamma", np.ones(channels)),
                                                    weights.get("beta", np.zeros(channels)),
                                                    weights["moving_mean"], weights["moving_variance"],
                                                    layer.epsilon)
        return scale.reshape(1, 1, channels, 1).astype(np.float32), bias.astype(np.float32)
    if type(layer).__name__ == "ImagePreprocessing":
        basis = np.concatenate([np.zeros((1, 3)), np.eye(3)]).reshape(1, 4, 1, 3).astype(np.float32)
        out = np.asarray(banet_layers.preprocess_images(basis, layer.mode), np.float64).reshape(4, 3)
        return (out[1:] - out[0]).astype(np.float32)[None, None], out[0].astype(np.float32)
    return None


def to_tf_keras(model, affine: bool = False) -> tf_keras.Model:
    """A flat tf_keras model of the same graph as the Keras 3 functional `model`, with its weights.

    Args:
        model: A functional Keras 3 BANet model.
        affine: Rewrite the per-pixel affine layers as 1x1 convolutions of
            the same function: `ImagePreprocessing`, and every
            BatchNormalization that no convolution precedes (BANet's
            pre-activation BNs; a BN after a convolution stays, for tfmot to
            fold). For QAT: int8 runtimes quantize a convolution's weights,
            while a standalone BN would stay float between a dequantize and a
            quantize. The BNs' statistics are frozen there, as they would be
            in any short fine-tune.

    Raises:
        TranslationError: a layer without a tf_keras counterpart, a
            non-float32 layer, or two layers of one name after inlining.
    """

    translated: dict[int, tuple] = {}  # id(Keras 3 layer) -> (Keras 3 layer, [(tf_keras layer, weights), ...])

    def operation_fn(layer):
        if isinstance(layer, keras.Model):  # the backbone, walked through in turn
            return lambda *args, **kwargs: internals.keras_run_through_graph(
                layer, args[0] if len(args) == 1 else list(args), operation_fn)
        if id(layer) not in translated:
            translated[id(layer)] = (layer, _translate(layer, affine))
        steps = [target for target, _ in translated[id(layer)][1]]

        def call(*args, **kwargs):
            if not steps:  # a folded output BN: the identity
                return args[0]
            # Keras 3 records its call defaults (mask=None, ...), which tf_keras layers may not take.
            x = steps[0](*args, **{k: v for k, v in kwargs.items() if v is not None})
            for step in steps[1:]:
                x = step(x)
            return x

        return call

    shape = tuple(model.input.shape[1:])
    images = tf_keras.Input(shape, name=model.input.name)
    outputs = internals.keras_run_through_graph(model, images, operation_fn)
    result = tf_keras.Model(images, outputs, name=model.name)
    names = [layer.name for layer in result.layers]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise TranslationError(f"{model.name}: layer names {duplicates} occur twice once the backbone is inlined")
    for source, steps in translated.values():
        for target, weights in steps:
            if len(weights) != len(target.weights) or any(
                    tuple(w.shape) != tuple(v.shape) for w, v in zip(weights, target.weights, strict=True)):
                raise TranslationError(
                    f"layer {source.name!r}: weights {[w.shape for w in weights]} do not match the tf_keras "
                    f"layer {target.name!r}'s {[tuple(v.shape) for v in target.weights]}")
            target.set_weights(weights)
    return result


def _after_convolution(layer) -> bool:
    """Whether a convolution computes `layer`'s input (Keras 3 keeps the graph's nodes private)."""

    convolutions = (keras.layers.Conv2D, keras.layers.DepthwiseConv2D)
    return any(isinstance(internals.keras_producer(t), convolutions) for t in internals.keras_input_tensors(layer))


def _translate(layer, affine: bool) -> list[tuple]:
    """`[(tf_keras layer, its weights), ...]`, applied in turn, for one Keras 3 layer; none for a folded BN.

    With `affine`, a per-pixel affine layer becomes a conv, and the export's
    output-BN folds (`banet_tf.deploy.fold`) go into the weights (`_folded`).
    """

    fold = getattr(layer, "output_bn_fold", None)
    if fold is not None or getattr(layer, "folded", False):
        if not affine:
            raise TranslationError(f"layer {layer.name!r} has an output BN folded in: such a model translates "
                                   "for QAT only (affine=True), where the BNs are frozen")
        return _folded(layer, fold)
    if affine and type(layer).__name__ in ("ContextPooling", "ContextUpsampling"):
        return _context_products(layer)
    batchnorm = isinstance(layer, keras.layers.BatchNormalization)
    rewrite = affine and not (batchnorm and _after_convolution(layer))
    weights = _affine_weights(layer) if rewrite else None
    if weights is not None:
        # A per-channel scale is a 1x1 depthwise convolution; the preprocessing's 3x3 matrix a 1x1 one.
        target = (tf_keras.layers.DepthwiseConv2D(1, name=layer.name) if batchnorm
                  else tf_keras.layers.Conv2D(weights[0].shape[-1], 1, name=layer.name))
        return [(target, list(weights))]
    cls, kwargs = _layer_config(layer, affine)
    target = cls(**kwargs)
    if affine and isinstance(target, tf_keras.layers.BatchNormalization):
        target.trainable = False
    return [(target, layer.get_weights())]


def _folded(layer, fold) -> list[tuple]:
    """The QAT translation of a layer that an output BN `x * s + o` was folded into, its share in the weights.

    The BN is frozen in QAT, so `s` and `o` are constants (`fold.affine`), and
    each Keras 3 layer's fold (`banet_tf.layers.OutputBatchNormFold`) becomes:

    - the folded BN itself: nothing (the identity);
    - stage i's 1x1 convolution: its kernel times `s_i`;
    - the global context's pooling, which now pools `s * local`: the pooling,
      then `1 / s` (0 where `s` is 0) on the cells, a 1x1 depthwise
      convolution on (H/32) x (W/32) cells named `<layer>_fold`;
    - its upsampling: `cells * s + o` as such a convolution, then the upsampling;
    - BANet-Local's context convolutions: bias i becomes `s_i * b_i + o_i`.
    """
    if fold is None:  # the BN
        return []
    scale, offset = (np.asarray(t, np.float64) for t in fold.affine(tf.float32))
    name = type(layer).__name__
    weights = layer.get_weights()
    if name in ("BlockConvolution", "MapwiseConvolution"):
        cls, kwargs = _layer_config(layer, affine=True)
        if name == "BlockConvolution":
            return [(cls(**kwargs), [(weights[0] * scale[fold.map_index]).astype(np.float32), *weights[1:]])]
        n = len(weights) // 2
        biases = [(scale[i] * b + offset[i]).astype(np.float32) for i, b in enumerate(weights[n:])]
        return [(cls(**kwargs), [*weights[:n], *biases])]
    cells = scale.shape[0]
    if name == "ContextPooling":
        inverse = np.divide(1.0, scale, out=np.zeros_like(scale), where=scale != 0)
        rescale = tf_keras.layers.DepthwiseConv2D(1, use_bias=False, name=f"{layer.name}_fold")
        return [*_context_products(layer), (rescale, [inverse.reshape(1, 1, cells, 1).astype(np.float32)])]
    if name == "ContextUpsampling":
        affine = tf_keras.layers.DepthwiseConv2D(1, name=f"{layer.name}_fold")
        return [(affine, [scale.reshape(1, 1, cells, 1).astype(np.float32), offset.astype(np.float32)]),
                *_context_products(layer)]
    raise TranslationError(f"layer {layer.name!r} ({name}) has an output BN folded in, which QAT cannot take")


def max_difference(model, tk_model, images: np.ndarray) -> float:
    """Largest absolute difference of the two models' outputs on `images`."""
    a = np.asarray(model(images, training=False))
    b = np.asarray(tk_model(images, training=False))
    return float(np.max(np.abs(a - b)))
