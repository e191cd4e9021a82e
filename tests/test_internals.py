"""The libraries' private APIs that `banet_tf.internals` wraps still do what the project relies on."""

from __future__ import annotations

import numpy as np
import pytest

from banet_tf import internals


@pytest.fixture(scope="module")
def keras_graph():
    import keras

    x = keras.Input((4, 4, 3), name="x")
    conv = keras.layers.Conv2D(2, 1, name="conv")
    relu = keras.layers.ReLU(name="relu")
    return keras.Model(x, relu(conv(x))), conv, relu


def test_keras_run_through_graph_calls_the_hook_for_each_layer(keras_graph):
    import keras

    model, conv, relu = keras_graph
    seen = []

    def operation_fn(layer):
        seen.append(layer.name)
        return lambda *args, **kwargs: layer(*args, **kwargs) * 0.0 if layer is relu else layer(*args, **kwargs)

    out = internals.keras_run_through_graph(model, keras.ops.ones((1, 4, 4, 3)), operation_fn)
    assert seen == ["conv", "relu"]
    assert np.all(keras.ops.convert_to_numpy(out) == 0)


def test_keras_producers_and_inputs_of_a_layer(keras_graph):
    model, conv, relu = keras_graph
    (tensor,) = internals.keras_input_tensors(relu)
    assert internals.keras_producer(tensor) is conv
    assert internals.keras_producer(internals.keras_input_tensors(conv)[0]).name == "x"


def test_tf_keras_consumers_in_connection_order():
    import tf_keras

    x = tf_keras.Input((3,))
    first = tf_keras.layers.Dense(2, name="first")
    a, b = tf_keras.layers.Dense(1, name="a"), tf_keras.layers.Dense(1, name="b")
    y = first(x)
    tf_keras.Model(x, [a(y), b(y)])
    assert [layer.name for layer in internals.tf_keras_consumers(first)] == ["a", "b"]
    assert internals.tf_keras_consumers(a) == []


@pytest.fixture(scope="module")
def tiny_tflite():
    import tensorflow as tf

    @tf.function(input_signature=[tf.TensorSpec((1, 4), tf.float32)])
    def f(x):
        return tf.nn.relu(x * 2.0 + 1.0)

    return tf.lite.TFLiteConverter.from_concrete_functions([f.get_concrete_function()], f).convert()


def test_litert_ops_lists_the_graph_in_order(tiny_tflite):
    from ai_edge_litert.interpreter import Interpreter

    interpreter = Interpreter(model_content=tiny_tflite)
    ops = internals.litert_ops(interpreter)
    assert [op["op_name"] for op in ops] == ["MUL", "ADD"]  # the ReLU fused into the ADD
    assert all({"inputs", "outputs"} <= set(op) for op in ops)


def test_the_quantization_debugger_compares_against_a_given_model():
    import tensorflow as tf

    @tf.function(input_signature=[tf.TensorSpec((1, 8), tf.float32)])
    def f(x):
        return tf.nn.relu(tf.matmul(x, tf.ones((8, 4))) + 1.0)

    converter = tf.lite.TFLiteConverter.from_concrete_functions([f.get_concrete_function()], f)
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    rng = np.random.default_rng(0)
    converter.representative_dataset = lambda: ([rng.normal(size=(1, 8)).astype(np.float32)] for _ in range(4))
    debugger = tf.lite.experimental.QuantizationDebugger(
        converter=converter, debug_dataset=lambda: ([np.ones((1, 8), np.float32)] for _ in range(2)))
    own = debugger.quant_model
    internals.rerun_quantization_debugger(debugger, tf.lite.Interpreter, own)
    assert debugger.quant_model is own and debugger.layer_statistics
