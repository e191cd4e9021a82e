"""The TFLite converter, configured in one place for every file the project writes: builtin ops only.

`make_converter(source, precision)` takes a SavedModel folder (its `serving_default` signature) or a
`(concrete function, trackable)` pair, and one of `PRECISIONS`:

- `float32`; `float16` (float16 weights); `dynamic` (int8 weights, activations quantized on the fly);
- `int8`: calibrated on `representative_images`, int8 builtins where they exist and float builtins for the
  rest (the float tail and what the float-layer selection keeps float, `banet_tf.deploy.int8`);
- `int8_only`: int8 builtins alone with int8 input and output (the head-form timing, `banet_tf.deploy.forms`);
- `qat_int8`: a fake-quantized graph, whose ranges are the quantization, with a uint8 input (`qat.convert`).
"""

from __future__ import annotations

import tensorflow as tf

from banet_tf.quiet import native_output

PRECISIONS = ("float32", "float16", "dynamic", "int8", "int8_only", "qat_int8")


def make_converter(source, precision: str, representative_images=None) -> tf.lite.TFLiteConverter:
    """A converter of `source` for `precision`; `representative_images` (for int8 and int8_only) is a callable
    returning an iterable of input arrays, each a calibration image (or the inputs' list, for several)."""
    if precision not in PRECISIONS:
        raise ValueError(f"Unknown precision {precision!r}. Valid precisions: {', '.join(PRECISIONS)}.")
    if isinstance(source, str):
        converter = tf.lite.TFLiteConverter.from_saved_model(source, signature_keys=["serving_default"])
    else:
        function, trackable = source
        converter = tf.lite.TFLiteConverter.from_concrete_functions([function], trackable)
    converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS]
    if precision == "float32":
        return converter
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    if precision == "float16":
        converter.target_spec.supported_types = [tf.float16]
    elif precision in ("int8", "int8_only"):
        if representative_images is None:
            raise ValueError(f"{precision} conversion needs representative images for calibration")
        converter.representative_dataset = lambda: (
            list(inputs) if isinstance(inputs, (list, tuple)) else [inputs] for inputs in representative_images())
        converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8] + (
            [tf.lite.OpsSet.TFLITE_BUILTINS] if precision == "int8" else [])
        if precision == "int8_only":  # int8 in and out: the ops alone are timed, not a quantization of the inputs
            converter.inference_input_type = converter.inference_output_type = tf.int8
    elif precision == "qat_int8":
        # The fake-quant ranges of the QAT graph are the quantization; the input range is [0, 255] at scale 1.
        converter.inference_input_type = tf.uint8
    return converter


def converted(converter: tf.lite.TFLiteConverter) -> bytes:
    """`converter.convert()`, its native notices kept off the terminal (BANET_VERBOSE=1 shows them)."""
    with native_output():
        return converter.convert()
