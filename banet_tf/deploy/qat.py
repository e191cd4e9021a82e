"""Quantization-aware fine-tuning with tensorflow-model-optimization, then an int8 `.tflite`.

    python deploy/export_tflite.py --qat --qat-steps 100     # the usual way: the export runs this module

    python -m banet_tf.deploy.qat --model runs/r/best.keras --data "$(jq -c .data runs/r/config.json)" \
        --split train --steps 100 --out banet_qat_int8.tflite

`deploy/export_tflite.py --qat` runs this module in its own process: tfmot
works on tf_keras models only, and importing it turns `tf.keras` into tf_keras
for the whole process. The run's Keras 3 model is rebuilt in tf_keras
(`banet_tf.deploy.legacy`), fake-quantization is inserted with tfmot's
default 8-bit scheme (depthwise kernels per output channel, as the converter
quantizes them: `QuantizeScheme`), and the model is fine-tuned for K steps on the run's
own training pipeline, towards the float model's own depth (distillation; or,
with `--target ground-truth`, on the ground truth with the run's loss). It
is then converted with builtin int8 ops only, taking uint8 RGB as the PTQ
model does.

The per-pixel affine layers (the input normalisation and the BNs that no
convolution precedes) become 1x1 convolutions of the same function, so that
they are quantized like any convolution rather than left float; BN
statistics are frozen during the fine-tune. What is quantized mirrors the
PTQ export: the backbone, the D2S modules and the
attention convolutions are int8; Eq. 2's softmax, Eq. 3's product and sum,
the sigmoid and the scaling to metres are left without fake-quantization, so
the converter keeps them float and the depth is float32 metres, not 256
levels.

The fake-quantized graph is made to be the graph that the converter writes,
so that the fine-tune corrects the deployed model's error and no other:
depthwise kernels per channel; the stage convolutions whose maps stay float
with weights fake-quantized only (`WeightsOnlyQuantizeConfig`); the attention
kernels left to the converter (see `_config_for`).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time

# tfmot imports tf_keras through tf.keras; make that explicit before TensorFlow loads.
os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
import tensorflow_model_optimization as tfmot  # noqa: E402
import tf_keras  # noqa: E402

from banet_tf import fileio  # noqa: E402
from banet_tf.deploy import legacy  # noqa: E402
from banet_tf.errors import run  # noqa: E402
from banet_tf.models.estimator import INT8_FLOAT_LAYERS  # noqa: E402
from banet_tf.quiet import native_output  # noqa: E402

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

    consumers = [node.outbound_layer for node in layer._outbound_nodes]
    feeds_int8 = any(not is_float(c.name) for c in consumers)
    if float_layers and re.fullmatch(float_layers, layer.name):
        return OutputQuantizeConfig() if feeds_int8 else NoQuantizeConfig()
    if float_layers and consumers and not feeds_int8 and isinstance(layer, tf_keras.layers.Conv2D) \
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
    if isinstance(layer, legacy.MapAddition):  # as tfmot quantizes Add
        return OutputQuantizeConfig()
    return None


def quantize_model(tk_model: tf_keras.Model, float_layers: str | None = None) -> tf_keras.Model:
    """The tf_keras BANet with fake-quantization inserted (tfmot's default 8-bit scheme plus the configs above).

    `tk_model` comes from `legacy.to_tf_keras(model, affine=True)`: its only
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


def _activation_range_variables(qat_model) -> dict[str, list]:
    """`{float layer name: [min, max variables]}` of every output/activation fake-quantizer, and the input's."""
    found: dict[str, list] = {}
    for layer in qat_model.layers:
        inner = getattr(layer, "layer", None)
        for variable in layer.weights:
            short = variable.name.split("/")[-1].split(":")[0]
            if type(layer).__name__ == "QuantizeLayer":  # the model input's fake-quantizer
                key = "__input__"
            elif inner is not None and short.startswith(("output_", "post_activation_", "pre_activation_")):
                key = inner.name
            else:
                continue
            if short.endswith(("_min", "_max")):
                found.setdefault(key, []).append(variable)
    return found


def initialise_ranges(tk_model, qat_model, images) -> int:
    """Sets each activation fake-quantizer's range to the float model's observed range on `images`, and the kernels'.

    tfmot starts every range at [-6, 6] and moves it by a 0.999 moving average,
    so a short fine-tune would keep ranges far from the real ones (the depth
    head's maps span other scales). Starting from the calibrated float ranges,
    as post-training quantization does, fine-tuning only refines them.

    Returns:
        How many ranges were set.
    """
    variables = _activation_range_variables(qat_model)
    names = [name for name in variables if name != "__input__"]
    probe = tf_keras.Model(tk_model.input, [tk_model.get_layer(name).output for name in names])

    @tf.function
    def ranges(x):
        outputs = probe(x, training=False)
        outputs = outputs if isinstance(outputs, (list, tuple)) else [outputs]
        return tf.stack([tf.reduce_min(o) for o in outputs]), tf.stack([tf.reduce_max(o) for o in outputs])

    low, high = None, None
    for image in images:
        lo, hi = (t.numpy() for t in ranges(tf.constant(image)))
        low = lo if low is None else np.minimum(low, lo)
        high = hi if high is None else np.maximum(high, hi)
    if low is None:
        raise ValueError("no calibration images to initialise the quantization ranges")
    bounds = dict(zip(names, zip(np.minimum(low, 0.0), np.maximum(high, 0.0), strict=True), strict=True))
    bounds["__input__"] = (0.0, 255.0)

    def assign():
        for name, pair in variables.items():
            lo, hi = bounds[name]
            for variable in pair:
                variable.assign(tf.fill(variable.shape, lo if variable.name.split(":")[0].endswith("_min") else hi))

    assign()
    # The kernels' ranges (tfmot's last-value quantizers, [-6, 6] until then) are set by a training-mode
    # call; it also moves the activation ranges by 0.1 % of a batch's range, which the second assign undoes.
    qat_model(tf.constant(images[0]), training=True)
    assign()
    return len(variables)


def convert_qat(qat_model, input_size) -> bytes:
    """The fine-tuned model as an int8 `.tflite`: uint8 RGB in, float32 metres out, builtin ops only."""
    from banet_tf.deploy.export import ExportError, check_deployable, dynamic_range_convolutions

    h, w = input_size
    function = tf.function(lambda images: qat_model(images, training=False))
    concrete = function.get_concrete_function(tf.TensorSpec((1, h, w, 3), tf.float32, name="images"))
    converter = tf.lite.TFLiteConverter.from_concrete_functions([concrete], qat_model)
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS]
    # The fake-quant ranges of the QAT graph are the quantization; the input range is [0, 255] at scale 1.
    converter.inference_input_type = tf.uint8
    try:
        with native_output():
            content = converter.convert()
    except Exception as error:  # the converter raises ConverterError and plain exceptions alike
        raise ExportError(f"qat_int8 conversion failed with builtin ops only: {error}") from error
    # The convolutions whose output stays float (`WeightsOnlyQuantizeConfig`, the float layers) get
    # int8 kernels, as in the post-training int8 model; a fake-quantized kernel is already on that grid.
    return check_deployable(dynamic_range_convolutions(content), "qat_int8")


def distillation_loss(depth, teacher_depth):
    """Mean |ln depth - ln teacher depth| over every pixel: the relative difference from the float model."""
    floor = 1e-3  # metres; a sigmoid output is never exactly 0, but its float32 log may be far below this
    return tf.reduce_mean(tf.abs(tf.math.log(tf.maximum(depth, floor)) - tf.math.log(tf.maximum(teacher_depth, floor))))


def difference_from_float(qat_model, teacher, images) -> float:
    """Median relative difference of the fake-quantized model's depth from the float model's on `images`."""
    from banet_tf.deploy.export import relative_difference

    return relative_difference([qat_model(tf.constant(x), training=False).numpy() for x in images],
                               [teacher(tf.constant(x), training=False).numpy() for x in images])


def fine_tune(qat_model, dataset, loss_fn, steps: int, learning_rate: float, log_every: int = 10,
              teacher=None) -> list[float]:
    """K steps of Adam on the fake-quantized model; returns the loss of each step. Stops on a NaN loss.

    With a `teacher` (the float model), the loss is `distillation_loss` towards
    the teacher's depth on the same batch and `loss_fn` is not used: the
    fine-tune then corrects what quantization changed, rather than going on
    training on the ground truth, which moves a briefly trained model away
    from the float model it should reproduce.
    """
    optimizer = tf_keras.optimizers.Adam(learning_rate)

    @tf.function
    def step(images, depth, mask):
        target = None if teacher is None else tf.stop_gradient(teacher(images, training=False))
        with tf.GradientTape() as tape:
            prediction = qat_model(images, training=True)
            loss = loss_fn(prediction, depth, mask) if teacher is None else distillation_loss(prediction, target)
        grads = tape.gradient(loss, qat_model.trainable_variables)
        optimizer.apply_gradients(zip(grads, qat_model.trainable_variables, strict=True))
        return loss

    losses, start = [], time.perf_counter()
    for n, batch in enumerate(dataset.take(steps), start=1):
        losses.append(float(step(batch["image"], batch["depth"], batch["mask"])))
        if not np.isfinite(losses[-1]):
            raise FloatingPointError(f"QAT step {n}: the loss is {losses[-1]}")
        if n % log_every == 0 or n == steps:
            rate = n / (time.perf_counter() - start)
            print(f"  qat step {n}/{steps}: loss {np.mean(losses[-log_every:]):.4f} ({rate:.2f} steps/s)", flush=True)
    return losses


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m banet_tf.deploy.qat", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, help="the trained .keras model")
    parser.add_argument("--data", required=True, help="the run's data config as JSON (config.json's \"data\")")
    parser.add_argument("--split", required=True, help="split to fine-tune and calibrate on (the run's training split)")
    parser.add_argument("--out", required=True, help="the .tflite to write (atomically)")
    parser.add_argument("--report", help="also write the step losses and timings here as JSON")
    parser.add_argument("--loss", choices=("silog", "l1"), default="silog", help="training loss (the run's)")
    parser.add_argument("--variance-focus", type=float, default=0.85, help="SILog's lambda (the run's)")
    parser.add_argument("--steps", type=int, default=100, help="fine-tuning steps K (default 100)")
    parser.add_argument("--batch-size", type=int, default=4, help="fine-tuning batch size (default 4)")
    parser.add_argument("--learning-rate", type=float, default=3e-6, help="Adam's learning rate (default 3e-6)")
    parser.add_argument("--target", choices=("float", "ground-truth"), default="float",
                        help="what the fine-tune fits: the float model's own depth (distillation, default) or the "
                             "ground truth with the run's loss")
    parser.add_argument("--float-layers", help="regular expression of the layer names to keep float, as the "
                             "post-training int8 export's float-layer selection did (default: the float tail only)")
    parser.add_argument("--calibration-samples", type=int, default=16,
                        help="images whose float ranges start the fake-quantizers (default 16)")
    parser.add_argument("--held-out-samples", type=int, default=16,
                        help="training images after the calibration ones on which the fine-tuned model is compared "
                             "with the calibrated one, against the float model; the closer is converted (default 16)")
    args = parser.parse_args(argv)
    for name in ("steps", "batch_size", "calibration_samples", "held_out_samples"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.learning_rate > 0:
        parser.error(f"--learning-rate must be > 0, got {args.learning_rate}")
    if not os.path.isfile(args.model):
        parser.error(f"model file not found: {args.model}")
    try:
        args.data = json.loads(args.data)
    except json.JSONDecodeError as error:
        parser.error(f"--data is not JSON ({error}): {args.data[:200]!r}")
    if not isinstance(args.data, dict):
        parser.error(f"--data must be a JSON object of DataConfig fields, got {type(args.data).__name__}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from banet_tf.config import DataConfig, from_dict
    from banet_tf.data.pipeline import build_dataset
    from banet_tf.data.registry import index_dataset
    from banet_tf.deploy.export import ExportError, input_size_of
    from banet_tf.losses import get_loss
    from banet_tf.models.estimator import load_model

    data = from_dict(DataConfig, args.data)
    model = load_model(args.model)
    input_size = input_size_of(model)
    tk_model = legacy.to_tf_keras(model, affine=True)
    index = index_dataset(data, args.split, progress=False)
    calibration = [np.asarray(b["image"], np.float32)
                   for b in build_dataset(index.head(args.calibration_samples), data, "calibration", 1)]
    gap = legacy.max_difference(model, tk_model, calibration[0])
    print(f"tf_keras rebuild of {model.name}: {len(tk_model.layers)} layers, max |depth difference| "
          f"{gap:.2e} m against Keras 3", flush=True)
    del model
    teacher = tk_model if args.target == "float" else None
    qat_model = quantize_model(tk_model, args.float_layers)
    count = initialise_ranges(tk_model, qat_model, calibration)
    print(f"fake-quantized: {count} activation ranges set from {len(calibration)} calibration images", flush=True)
    dataset = build_dataset(index, data, "train", args.batch_size, repeat=None)
    # The fine-tune stays only if it brings the model closer to the float model, on images other than
    # those that set the ranges (the calibration images come first in the training split, these next).
    held_out = [np.asarray(b["image"], np.float32) for b in build_dataset(
        index.head(args.calibration_samples + args.held_out_samples), data, "calibration", 1)][
        args.calibration_samples:] or calibration
    start_weights = qat_model.get_weights()
    before = difference_from_float(qat_model, tk_model, held_out)
    start = time.perf_counter()
    try:
        losses = fine_tune(qat_model, dataset, get_loss(args.loss, args.variance_focus), args.steps,
                           args.learning_rate, teacher=teacher)
    except FloatingPointError as error:
        print(f"error: {error}; nothing written", file=sys.stderr)
        return 3
    train_s = time.perf_counter() - start
    after = difference_from_float(qat_model, tk_model, held_out)
    kept = after <= before
    if not kept:
        qat_model.set_weights(start_weights)
    which = "held-out" if held_out is not calibration else "calibration (the split has no others)"
    print(f"median relative difference from the float model on {len(held_out)} {which} images: "
          f"{100 * before:.2f} % before the fine-tune, {100 * after:.2f} % after; "
          f"{'the fine-tuned' if kept else 'the calibrated (not fine-tuned)'} model is converted", flush=True)
    print("converting to int8 (about 2 minutes on 2 cores) ...", flush=True)
    try:
        content = convert_qat(qat_model, input_size)
    except ExportError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    fileio.write_bytes(args.out, content)
    print(f"wrote {args.out} ({len(content) / 1e6:.2f} MB)")
    if args.report:
        fileio.write_json(args.report, {"model": os.path.abspath(args.model), "steps": args.steps,
                                        "batch_size": args.batch_size, "learning_rate": args.learning_rate,
                                        "target": args.target, "float_layers": args.float_layers,
                                        "keras3_tf_keras_max_diff_m": gap, "losses": losses,
                                        "train_s": round(train_s, 1), "ranges_initialised": count,
                                        "held_out_images": len(held_out),
                                        "difference_from_float": {"before": before, "after": after},
                                        "fine_tune_kept": kept})
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
