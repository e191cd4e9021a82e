"""int8 outputs that only float ops read get their own range (banet_tf.deploy.output_ranges)."""

import numpy as np
import pytest
from conftest import run_tflite


def test_int8_grid_holds_zero_as_tflite_sets_it():
    from banet_tf.deploy.output_ranges import int8_grid

    assert int8_grid(-1.0, 1.0) == pytest.approx((2 / 255, 0), abs=1e-9)
    scale, zero_point = int8_grid(0.5, 6.0)  # widened to [0, 6]
    assert scale == pytest.approx(6 / 255) and zero_point == -128
    with pytest.raises(ValueError, match=r"max > min, got \[0.0, 0.0\]"):
        int8_grid(0.0, 0.0)


def _two_stage_stack():
    """Two 1x1 convolutions, one with a range 40 times the other's, reshaped and concatenated, as BANet's
    map stacks concatenate five stages' maps; the concatenation and what follows are what stay float."""
    import keras

    images = keras.Input((8, 8, 3), batch_size=1)
    small = keras.layers.Conv2D(4, 1, name="small")(images)
    wide = keras.layers.Conv2D(4, 1, name="wide")(images)
    stack = keras.layers.Concatenate(name="stack")([keras.layers.Reshape((64, 4), name="small_moved")(small),
                                                    keras.layers.Reshape((64, 4), name="wide_moved")(wide)])
    model = keras.Model(images, keras.layers.Rescaling(0.5, name="after")(stack))
    rng = np.random.default_rng(0)
    model.get_layer("small").set_weights([rng.normal(0, 0.5, (1, 1, 3, 4)), np.zeros(4)])
    model.get_layer("wide").set_weights([rng.normal(0, 20.0, (1, 1, 3, 4)), np.zeros(4)])
    return model


def test_a_convolution_that_only_float_ops_read_gets_its_own_range():
    import tensorflow as tf

    from banet_tf.deploy import int8, output_ranges
    from banet_tf.runtime.litert import interpreter_of

    model = _two_stage_stack()
    rng = np.random.default_rng(1)
    samples = [rng.uniform(-1, 1, (1, 8, 8, 3)).astype(np.float32) for _ in range(8)]
    float_content = tf.lite.TFLiteConverter.from_keras_model(model).convert()
    converter = tf.lite.TFLiteConverter.from_keras_model(model)
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    converter.representative_dataset = lambda: ([x] for x in samples)
    op_outputs = int8._op_outputs(float_content)
    stack = int8._of_layers(op_outputs, "stack") + op_outputs[-1:]  # kept float
    with int8._debugger_quiet():
        debugger = tf.lite.experimental.QuantizationDebugger(
            converter=converter, debug_dataset=lambda: ([x] for x in samples[:1]),
            debug_options=tf.lite.experimental.QuantizationDebugOptions(denylisted_nodes=stack))
        shared = debugger.get_nondebug_quantized_model()
    ranges = output_ranges.calibrated_ranges(debugger.calibrated_model)
    own, changed = output_ranges.own_output_ranges(shared, ranges)

    def scales(content):
        interpreter = interpreter_of(model_content=content)
        return {t["name"]: t["quantization"][0] for t in interpreter.get_tensor_details()}

    small = next(name for name in ranges if "/small_1/" in name or name.endswith("/small/BiasAdd"))
    wide = next(name for name in ranges if "/wide_1/" in name or name.endswith("/wide/BiasAdd"))
    before, after = scales(shared), scales(own)
    # The quantizer gave the small convolution the wide one's scale, for the concatenation's sake, though
    # the concatenation is float; now each has its own, and the moves that read it carry it.
    assert before[small] == pytest.approx(before[wide])
    assert after[small] == pytest.approx(output_ranges.int8_grid(*ranges[small])[0])
    assert after[small] < before[small] / 10 and after[wide] == pytest.approx(before[wide])
    assert [row["tensor"] for row in changed] == [small]
    moved = next(name for name in after if "small_moved" in name)
    assert after[moved] == after[small]
    # And the small convolution's int8 output is as close to float as its own range allows.
    x = rng.uniform(-1, 1, (1, 8, 8, 3)).astype(np.float32)
    reference = run_tflite(float_content, x)[:, :4]
    error_before = np.sqrt(np.mean((run_tflite(shared, x)[:, :4] - reference) ** 2))
    error_after = np.sqrt(np.mean((run_tflite(own, x)[:, :4] - reference) ** 2))
    assert error_after < error_before / 5, (error_before, error_after)
    # The parity report's per-layer errors are measured on the same ranges as the file's.
    rows = {row["tensor"]: row for row in int8.layer_errors(debugger, ranges, top=20)}
    measured = rows[small + "1"]  # the debugger's int8 tensor: the name with a suffix
    assert measured["scale"] == pytest.approx(after[small]) and measured["rmse_over_std"] < 0.05, rows
    # A model whose int8 outputs an int8 op reads is left as it is.
    with int8._debugger_quiet():
        debugger.options = tf.lite.experimental.QuantizationDebugOptions(denylisted_nodes=[])
        all_int8 = debugger.get_nondebug_quantized_model()
    assert output_ranges.own_output_ranges(all_int8, ranges)[1] == []


def test_the_change_is_described_in_one_line():
    from banet_tf.deploy.output_ranges import describe

    assert describe([]) == "no int8 output that only float ops read was on a shared range"
    line = describe([{"tensor": "a", "scale": 0.5, "own_scale": 0.1}, {"tensor": "b", "scale": 0.2, "own_scale": 0.1}])
    assert line.startswith("2 int8 convolution outputs") and "up to 5.0x finer" in line
