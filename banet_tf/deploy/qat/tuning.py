"""The fake-quantized model's starting ranges and its fine-tune towards the float model."""

from __future__ import annotations

import time

import numpy as np
import tensorflow as tf
import tf_keras

from banet_tf import internals
from banet_tf.deploy import input_grid
from banet_tf.deploy.scoring import relative_difference
from banet_tf.models import names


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


def _is_max(variable) -> bool:
    """Whether a range variable is a maximum (`..._max`) rather than a minimum."""
    return variable.name.split(":")[0].endswith("_max")


# The input normalisation's layer (a 1x1 convolution in the QAT graph, `rewrite.to_tf_keras(affine=True)`).
PREPROCESSING = names.PREPROCESSING


def _full_input_range(layer, observed) -> tuple[float, float]:
    """The range of a per-channel affine `layer` over all of [0, 255], joined with the `observed` one.

    Calibration images need not reach 0 or 255 in every channel (one without
    a saturated pixel spans e.g. [0, 232]); a range from them would clip
    the brighter pixels of a real frame. The map is affine per channel, so
    its extremes are those of two constant images, 0 and 255.
    """
    shape = (1, 1, 1, 3)
    ends = np.concatenate([layer(tf.fill(shape, value)).numpy().ravel() for value in (0.0, 255.0)])
    return float(min(ends.min(), observed[0])), float(max(ends.max(), observed[1]))


def initialise_ranges(tk_model, qat_model, images) -> int:
    """Sets each activation fake-quantizer's range to the float model's observed range on `images`, and the kernels'.

    tfmot starts every range at [-6, 6] and moves it by a 0.999 moving average,
    so a short fine-tune would keep ranges far from the real ones (the depth
    head's maps span other scales). Starting from the calibrated float ranges,
    as post-training quantization does, fine-tuning only refines them. The
    input and its normalisation get the range of all of [0, 255], as in the
    post-training int8 model (`input_grid.full_input_range`).

    Returns:
        How many ranges were set.
    """
    variables = _activation_range_variables(qat_model)
    names = [name for name in variables if name != "__input__"]
    probe = tf_keras.Model(tk_model.input, [tk_model.get_layer(name).output for name in names])

    @tf.function(autograph=False)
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
    if PREPROCESSING in bounds:
        bounds[PREPROCESSING] = _full_input_range(tk_model.get_layer(PREPROCESSING), bounds[PREPROCESSING])

    def assign():
        for name, pair in variables.items():
            lo, hi = bounds[name]
            for variable in pair:
                variable.assign(tf.fill(variable.shape, hi if _is_max(variable) else lo))

    assign()
    # The kernels' ranges (tfmot's last-value quantizers, [-6, 6] until then) are set by a training-mode
    # call; it also moves the activation ranges by 0.1 % of a batch's range, which the second assign undoes.
    qat_model(tf.constant(images[0]), training=True)
    assign()
    return len(variables)


def _inner(qat_model, name: str):
    """The float layer `name` inside its tfmot wrapper in `qat_model` (or the layer itself, if not wrapped)."""
    for layer in qat_model.layers:
        if getattr(layer, "layer", layer).name == name:
            return getattr(layer, "layer", layer)
    raise KeyError(name)


def shift_input_normalisation(preprocessing, convolution, batchnorm, shift: np.ndarray) -> None:
    """Adds `shift` to the normalisation's output and takes it back in the first convolution (or its BN).

    A constant `shift[i]` on input channel i adds `sum(kernel[..., i, o]) * shift[i]`
    to convolution output o, which its bias, or the beta of the
    BatchNormalization after it, takes back; so the model computes the same
    function, except that the convolution's zero padding is not shifted (the
    border taps differ by `shift`, half a gray level).
    """
    preprocessing.bias.assign(preprocessing.bias.numpy() + shift)
    offset = input_grid.shift_offset(convolution.kernel.numpy(), shift)
    if convolution.use_bias:
        convolution.bias.assign(convolution.bias.numpy() - offset)
        return
    gamma = batchnorm.gamma.numpy() if batchnorm.scale else np.ones_like(offset)
    batchnorm.beta.assign(batchnorm.beta.numpy() - gamma / np.sqrt(batchnorm.moving_variance.numpy()
                                                                    + batchnorm.epsilon) * offset)


def align_input_grid(tk_model, qat_model) -> dict | None:
    """Every gray level of the input on the int8 grid of its normalisation, exactly; None where that cannot be.

    The normalisation's output is fake-quantized on the range of all of
    [0, 255] (`initialise_ranges`), one gray level per step for
    mobilenet_v2, but with each value on a rounding tie
    (`banet_tf.deploy.input_grid`): the converted model and the
    fake-quantized graph then rounded every pixel to opposite sides, and on
    seed 3 of the sample recipe the converted file was 2.51 % (median) from
    its fake-quantized graph in depth, on 4 training images. Shifted by half
    a step, with the first convolution taking the shift back
    (`shift_input_normalisation`), the input reaches the backbone exact in
    both (1.14 %; the rest is the rounding of int8 kernels, which grows
    layer by layer). The range is returned in `range_variables` so
    that the fine-tune keeps it (its moving average would narrow it to the
    batches' range and move the grid off the gray levels).

    Returns:
        `{"shift", "step", "range", "compensated_in", "range_variables"}`, or
        None where the model has no such normalisation: no 1x1 convolution
        named `preprocessing` feeding one convolution (with a bias or a
        BatchNormalization after it), or slopes other than one step.
    """
    variables = _activation_range_variables(qat_model).get(PREPROCESSING)
    if not variables:
        return None
    consumers = internals.tf_keras_consumers(tk_model.get_layer(PREPROCESSING))
    if len(consumers) != 1 or type(consumers[0]) is not tf_keras.layers.Conv2D:
        return None
    convolution = consumers[0]
    after = internals.tf_keras_consumers(convolution)
    batchnorm = after[0] if len(after) == 1 and isinstance(after[0], tf_keras.layers.BatchNormalization) else None
    if not convolution.use_bias and batchnorm is None:
        return None
    preprocessing = _inner(qat_model, PREPROCESSING)
    low = min(float(np.min(v.numpy())) for v in variables if not _is_max(v))
    high = max(float(np.max(v.numpy())) for v in variables if _is_max(v))
    step = (high - low) / 255.0
    # One input channel per output channel (a permutation in caffe mode): the slope is the column's sum.
    shift = input_grid.grid_shift(np.abs(preprocessing.kernel.numpy()[0, 0]).sum(axis=0),
                                  preprocessing.bias.numpy(), step)
    if shift is None:
        return None
    shift_input_normalisation(preprocessing, _inner(qat_model, convolution.name),
                              _inner(qat_model, batchnorm.name) if batchnorm is not None else None, shift)
    bounds = (low + float(shift.min()), high + float(shift.max()))
    pins = []
    for variable in variables:
        value = bounds[1] if _is_max(variable) else bounds[0]
        variable.assign(tf.fill(variable.shape, value))
        pins.append((variable, value))
    return {"shift": [float(v) for v in shift], "step": step, "range": list(bounds),
            "compensated_in": (batchnorm or convolution).name, "range_variables": pins}


def range_pins(qat_model) -> list[tuple]:
    """`(variable, value)` of every activation range as it is now, for `fine_tune(fixed_ranges=...)`.

    The fine-tune's batches are augmented training images (brightness,
    contrast, colour, flips), whose activations the moving averages would
    follow away from the calibrated ranges, which are the eval path's. On
    seed 4 of the sample recipe, with the ranges moving, the converted file
    was 1.25 % from float32 on val (median relative difference) and 1.60 %
    on the Middlebury photo; with them kept, 1.20 % and 1.28 %.
    """
    return [(variable, variable.numpy()) for variables in _activation_range_variables(qat_model).values()
            for variable in variables]


def distillation_loss(depth, teacher_depth):
    """Mean |ln depth - ln teacher depth| over every pixel: the relative difference from the float model."""
    floor = 1e-3  # metres; a sigmoid output is never exactly 0, but its float32 log may be far below this
    return tf.reduce_mean(tf.abs(tf.math.log(tf.maximum(depth, floor)) - tf.math.log(tf.maximum(teacher_depth, floor))))


def difference_from_float(qat_model, teacher):
    """A measure of the fake-quantized model's depth against the float model's: `measure(images)` is the
    median relative difference on `images`.

    Both models run as one graph, traced on the first call and run again on the next (the measure before the
    fine-tune and after it): called eagerly, a tf_keras functional model walks its 300 layers in Python on
    every image (0.6 s an image for the two, 30 s of a two-step QAT's 90).
    """
    both = tf.function(lambda x: (qat_model(x, training=False), teacher(x, training=False)), autograph=False)

    def measure(images) -> float:
        depths = [[t.numpy() for t in both(tf.constant(x))] for x in images]
        return relative_difference([d[0] for d in depths], [d[1] for d in depths])

    return measure


def fine_tune(qat_model, dataset, loss_fn, steps: int, learning_rate: float, log_every: int = 10,
              teacher=None, fixed_ranges=()) -> list[float]:
    """K steps of Adam on the fake-quantized model; returns the loss of each step. Stops on a NaN loss.

    With a `teacher` (the float model), the loss is `distillation_loss` towards
    the teacher's depth on the same batch and `loss_fn` is not used: the
    fine-tune then corrects what quantization changed, rather than going on
    training on the ground truth, which moves a briefly trained model away
    from the float model it should reproduce. `fixed_ranges`, `(variable,
    value)` pairs, are set back after every step, so that the moving
    average does not move them (`align_input_grid`'s, or all: `range_pins`).
    """
    optimizer = tf_keras.optimizers.Adam(learning_rate)

    @tf.function(autograph=False)
    def step(images, depth, mask):
        target = None if teacher is None else tf.stop_gradient(teacher(images, training=False))
        with tf.GradientTape() as tape:
            prediction = qat_model(images, training=True)
            loss = loss_fn(prediction, depth, mask) if teacher is None else distillation_loss(prediction, target)
        grads = tape.gradient(loss, qat_model.trainable_variables)
        optimizer.apply_gradients(zip(grads, qat_model.trainable_variables, strict=True))
        for variable, value in fixed_ranges:
            variable.assign(tf.broadcast_to(tf.constant(value, variable.dtype), variable.shape))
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
