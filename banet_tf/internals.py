"""The libraries' private APIs the project needs, each where no public one does the job, in one place.

`tests/test_internals.py` exercises every function here against the installed libraries, so that a release
that renames or changes one fails there, by name, rather than somewhere in an export. Nothing here imports a
library: each function takes the library's object, so the TensorFlow-free runtime can use `litert_ops`.

- `litert_ops`: LiteRT's `Interpreter._get_ops_details`. LiteRT lists tensors publicly, not the graph's ops.
- `keras_run_through_graph`: Keras 3's `Functional._run_through_graph`. Keras 3 has no public graph walk with
  a per-layer hook.
- `keras_producer`, `keras_input_tensors`: Keras 3's `KerasTensor._keras_history` and `Layer._inbound_nodes`:
  which layer made a symbolic tensor, and what a layer was called on.
- `tf_keras_consumers`: tf_keras's `Layer._outbound_nodes`: which layers read a layer's output.
- `rerun_quantization_debugger`: TF's `QuantizationDebugger._quant_interpreter` and `_initialize_stats`. The
  debugger takes no quantized model but its own.
- `keras_ordered_export_archive`: Keras 3's `ExportArchive._filter_and_track_resources` and the archive's
  `_tf_trackable._all_variables`. The archive lists the variables its endpoints capture in an order that
  changes from process to process, and a SavedModel's bytes with it; there is no public way to order them.
- `tf_function_memory_optimizer_off`: the Grappler options of TF's eager function calls
  (`context.function_call_options`). `tf.config.optimizer.set_experimental_options` has no toggle for the
  memory optimizer, whose AddN rewrite makes gradients differ from run to run (`banet_tf.determinism`).
"""

from __future__ import annotations


def litert_ops(interpreter) -> list[dict]:
    """Every node of a LiteRT interpreter's graph, in order: `op_name`, `inputs`, `outputs` (tensor indices)."""
    return interpreter._get_ops_details()


def keras_run_through_graph(model, inputs, operation_fn):
    """Calls a Keras 3 functional `model` on `inputs`, each of its layers replaced by `operation_fn(layer)`."""
    return model._run_through_graph(inputs, operation_fn)


def keras_producer(tensor):
    """The Keras 3 layer whose output a symbolic tensor of a functional graph is."""
    return tensor._keras_history[0]


def keras_input_tensors(layer) -> list:
    """The symbolic tensors a Keras 3 layer of a functional graph was first called on."""
    return list(layer._inbound_nodes[0].input_tensors)


def tf_keras_consumers(layer) -> list:
    """The tf_keras layers that take `layer`'s output, in the order they were connected."""
    return [node.outbound_layer for node in layer._outbound_nodes]


def rerun_quantization_debugger(debugger, interpreter_class, quantized_model: bytes) -> None:
    """Makes a `tf.lite.experimental.QuantizationDebugger` compare against `quantized_model` instead of the
    model it quantized itself, and runs it (`interpreter_class`: `tf.lite.Interpreter`)."""
    debugger.quant_model = quantized_model
    debugger._quant_interpreter = interpreter_class(model_content=quantized_model)
    debugger._initialize_stats()
    debugger.run()


def tf_function_memory_optimizer_off(eager_context) -> None:
    """Turns Grappler's memory optimizer off for the `tf.function` calls this thread makes from now on.

    `eager_context` is `tensorflow.python.eager.context.context()`. A function is optimized on its first call,
    so this holds for the functions first called after it.
    """
    from tensorflow.core.protobuf import config_pb2, rewriter_config_pb2

    options = eager_context.function_call_options
    config = config_pb2.ConfigProto.FromString(options.config_proto_serialized)
    config.graph_options.rewrite_options.memory_optimization = rewriter_config_pb2.RewriterConfig.NO_MEM_OPT
    options.config_proto_serialized = config


def keras_ordered_export_archive(archive_class, model):
    """A `keras.export.ExportArchive` (`archive_class`) whose SavedModel lists the variables `model`'s endpoints
    use in `model.variables`' order (variables of no layer of `model` last, as captured)."""
    rank = {id(variable.value): i for i, variable in enumerate(model.variables)}
    # `ExportArchive()` makes an archive of the backend's own class (its `__new__`): that class is the one to extend.

    class OrderedExportArchive(type(archive_class())):
        def _filter_and_track_resources(self):
            super()._filter_and_track_resources()
            captured = list(enumerate(self._tf_trackable._all_variables))
            captured.sort(key=lambda item: (rank.get(id(item[1]), len(rank)), item[0]))
            self._tf_trackable._all_variables = [variable for _, variable in captured]

    return OrderedExportArchive()
