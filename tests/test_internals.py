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


def test_the_memory_optimizer_is_off_for_the_function_calls_that_follow():
    import tensorflow as tf
    from tensorflow.core.protobuf import config_pb2, rewriter_config_pb2
    from tensorflow.python.eager import context

    internals.tf_function_memory_optimizer_off(context.context())
    config = config_pb2.ConfigProto.FromString(context.context().function_call_options.config_proto_serialized)
    assert config.graph_options.rewrite_options.memory_optimization == rewriter_config_pb2.RewriterConfig.NO_MEM_OPT
    x = tf.Variable(np.arange(4, dtype=np.float32))

    @tf.function
    def gradient():  # x read three times: its gradient is an AddN of three, the optimizer's case
        with tf.GradientTape() as tape:
            y = tf.reduce_sum(x * 2.0) + tf.reduce_sum(x * 3.0) + tf.reduce_sum(x * 4.0)
        return tape.gradient(y, x)

    np.testing.assert_array_equal(gradient().numpy(), np.full(4, 9.0, np.float32))


def _variables_of_saved_archive(folder) -> list[str]:
    from tensorflow.core.protobuf import saved_model_pb2

    saved = saved_model_pb2.SavedModel.FromString((folder / "saved_model.pb").read_bytes())
    graph = saved.meta_graphs[0].object_graph_def
    (listed,) = (child.node_id for child in graph.nodes[0].children if child.local_name == "_all_variables")
    return [graph.nodes[child.node_id].variable.name for child in graph.nodes[listed].children]


def test_the_ordered_export_archive_lists_the_variables_in_the_models_order(tmp_path):
    import keras
    import tensorflow as tf

    class ReadsBackwards(keras.layers.Layer):  # its second weight read first: captured out of the model's order
        def build(self, input_shape):
            self.first = self.add_weight(shape=(input_shape[-1],), initializer="ones", name="first")
            self.second = self.add_weight(shape=(input_shape[-1],), initializer="zeros", name="second")

        def call(self, x):
            return (x + self.second) * self.first

    x = keras.Input((4, 4, 3))
    y = ReadsBackwards(name="backwards")(keras.layers.Conv2D(2, 1, name="conv")(x))
    model = keras.Model(x, keras.layers.Dense(3, name="dense")(y))
    signature = [tf.TensorSpec((1, 4, 4, 3), tf.float32)]
    listed = {}
    for name, archive in (("plain", keras.export.ExportArchive()),
                          ("ordered", internals.keras_ordered_export_archive(keras.export.ExportArchive, model))):
        archive.track(model)
        archive.add_endpoint(name="serve", fn=lambda images: model(images, training=False), input_signature=signature)
        archive.write_out(str(tmp_path / name))
        listed[name] = _variables_of_saved_archive(tmp_path / name)
    in_order = [variable.path for variable in model.variables]
    # Keras' own archive lists them as the endpoint read them (the second weight first); the wrapper, as the
    # model holds them.
    assert listed["plain"] != in_order and sorted(listed["plain"]) == sorted(in_order)
    assert listed["ordered"] == in_order
