"""The LiteRT form of the attention fusion that runs fastest on the exporting machine.

The fusion G of Eq. 2 (a 3x3 convolution of 10 -> 5 maps at full
resolution) has two exact forms (`banet_tf.layers.BlockConvolution`): the
plain convolution, and the same convolution on blocks of 1 x 4 pixels. Which
is faster depends on the CPU. Where int8 has dot-product instructions
(AVX-512 VNNI, AVX-VNNI, Arm's dotprod) the blocks' wider channels fill the
GEMM kernels and run about four times faster; on AVX2 without VNNI the plain
convolution was the faster one. The export therefore times both, as
one-layer int8 models of the model's size under LiteRT, and keeps the
faster; `export.json` records both timings and the form kept.
"""

from __future__ import annotations

import time

import numpy as np

FUSION_LAYER = "attention_logits"
# name -> block of `BlockConvolution`; (1, 1) is the plain convolution.
FUSION_FORMS = {"1x4 blocks": (1, 4), "plain": (1, 1)}
TIMED_RUNS = 30


def _int8_latency_ms(input_shape, kernel_shape, block, threads: int, runs: int) -> float:
    """Median int8 latency under LiteRT of `conv_same_on_blocks` in one form (weights: constants of these shapes)."""
    import warnings

    import tensorflow as tf

    from banet_tf.fast.blocks import conv_same_on_blocks
    from banet_tf.quiet import native_output
    from banet_tf.runtime.litert import interpreter_of

    rng = np.random.default_rng(0)
    kernel = tf.constant(rng.normal(size=kernel_shape).astype(np.float32))
    bias = tf.constant(rng.normal(size=kernel_shape[-1:]).astype(np.float32))
    module = tf.Module()
    module.fusion = tf.function(lambda x: conv_same_on_blocks(x, kernel, bias, block))
    function = module.fusion.get_concrete_function(tf.TensorSpec((1, *input_shape), tf.float32))
    converter = tf.lite.TFLiteConverter.from_concrete_functions([function], module)
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    converter.representative_dataset = lambda: ([rng.normal(size=(1, *input_shape)).astype(np.float32)]
                                                for _ in range(2))
    converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    # int8 in and out: the convolution alone is timed, not a quantization of its input.
    converter.inference_input_type = converter.inference_output_type = tf.int8
    with native_output(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Statistics for quantized inputs")
        content = converter.convert()
    interpreter = interpreter_of(threads, model_content=content)
    with native_output():  # the XNNPACK delegate's start-up line
        interpreter.allocate_tensors()
        for _ in range(3):
            interpreter.invoke()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        interpreter.invoke()
        times.append(1000.0 * (time.perf_counter() - start))
    return float(np.median(times))


def choose_fusion_form(model, threads: int, runs: int = TIMED_RUNS) -> dict | None:
    """Sets `model`'s fusion convolution to its fastest form here; returns the timings, or None if it has none.

    Each form is timed twice, alternately, as the median of `runs` invocations; the lower of its two
    medians counts. The
    choice changes how the layer is computed, not what: both forms are the
    same function (tests/test_blocks.py).

    Returns:
        `{"kept": form name, "int8_ms": {form name: median ms}, "threads": threads}`.
    """
    from banet_tf.layers import BlockConvolution

    names = {layer.name for layer in model.layers}
    layer = model.get_layer(FUSION_LAYER) if FUSION_LAYER in names else None
    if not isinstance(layer, BlockConvolution):
        return None
    input_shape = tuple(int(d) for d in layer.input.shape[1:])
    kernel_shape = tuple(int(d) for d in layer.kernel.shape)
    timings: dict[str, list[float]] = {name: [] for name in FUSION_FORMS}
    for _ in range(2):  # alternately, so that a noisy neighbour does not pick the form
        for name, block in FUSION_FORMS.items():
            timings[name].append(_int8_latency_ms(input_shape, kernel_shape, block, threads, runs))
    medians = {name: round(min(values), 3) for name, values in timings.items()}
    kept = min(medians, key=medians.get)
    layer.block = FUSION_FORMS[kept]
    return {"kept": kept, "int8_ms": medians, "threads": threads}
