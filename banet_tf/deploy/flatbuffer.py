"""A `.tflite` flatbuffer read, walked and edited: the helpers every export step shares.

Built on TensorFlow's own `flatbuffer_utils` (reading and writing the object API) and the TFLite schema;
what they lack (operator codes by name, producers and readers of tensors, float constants) is here, once.
"""

from __future__ import annotations

import numpy as np
from tensorflow.lite.python import schema_py_generated as schema
from tensorflow.lite.tools import flatbuffer_utils

BuiltinOperator = schema.BuiltinOperator
TensorType = schema.TensorType
_BUILTIN_NAMES = {value: name for name, value in vars(BuiltinOperator).items() if name.isupper()}
TENSOR_TYPE_NAMES = {value: name.lower() for name, value in vars(TensorType).items() if not name.startswith("_")}


def read(content: bytes):
    """The model object (`schema.ModelT`) of a `.tflite`. Buffers the writer put after the flatbuffer, by
    offset (as ai-edge-quantizer does), are read in; every buffer's data is a numpy uint8 array, which the
    flatbuffer builder copies whole where it packs other sequences byte by byte."""
    model = flatbuffer_utils.read_model_from_bytearray(bytearray(content))
    for buffer in model.buffers:
        if buffer.data is not None and not isinstance(buffer.data, np.ndarray):
            buffer.data = np.frombuffer(bytes(buffer.data), np.uint8)
    return model


def write(model) -> bytes:
    """The `.tflite` bytes of a model object."""
    return bytes(flatbuffer_utils.convert_object_to_bytearray(model))


def builtin_code(code) -> int:
    """An operator code's builtin operator (the schema keeps codes below 127 in a deprecated field too)."""
    return max(code.builtinCode, code.deprecatedBuiltinCode)


def op_codes(model) -> list[int]:
    """The builtin operator of each of the model's operator codes, by `op.opcodeIndex`."""
    return [builtin_code(code) for code in model.operatorCodes]


def op_kinds(model) -> list[str]:
    """Each operator code's name, by `op.opcodeIndex`: the builtin's (`CONV_2D`), or a custom op's own code."""
    kinds = []
    for code in model.operatorCodes:
        builtin = builtin_code(code)
        if builtin == BuiltinOperator.CUSTOM and code.customCode is not None:
            custom = code.customCode
            kinds.append(custom.decode() if isinstance(custom, bytes) else str(custom))
        else:
            kinds.append(_BUILTIN_NAMES.get(builtin, str(builtin)))
    return kinds


def opcode_index(model, builtin: int) -> int:
    """The index of `builtin`'s operator code in `model`, added (version 1) if absent."""
    for index, code in enumerate(model.operatorCodes):
        if builtin_code(code) == builtin:
            return index
    code = schema.OperatorCodeT()
    code.builtinCode, code.deprecatedBuiltinCode, code.version = builtin, min(builtin, 127), 1
    model.operatorCodes.append(code)
    return len(model.operatorCodes) - 1


def tensor_name(tensor) -> str:
    return tensor.name.decode() if isinstance(tensor.name, bytes) else tensor.name


def tensor_names(graph) -> list[str]:
    """The name of each tensor of a subgraph, by index."""
    return [tensor_name(tensor) for tensor in graph.tensors]


def producers(graph) -> dict[int, object]:
    """`{tensor index: the op that writes it}` of a subgraph."""
    return {int(out): op for op in graph.operators for out in op.outputs}


def readers(graph) -> dict[int, list]:
    """`{tensor index: the ops that read it, in graph order}` of a subgraph."""
    found: dict[int, list] = {}
    for op in graph.operators:
        for index in op.inputs:
            found.setdefault(int(index), []).append(op)
    return found


def constant(model, tensor) -> np.ndarray:
    """The float32 values of a constant tensor of a model object, in its shape."""
    values = np.frombuffer(bytes(bytearray(model.buffers[tensor.buffer].data)), np.float32)
    return values.reshape([int(n) for n in tensor.shape]) if tensor.shape is not None else values


def set_constant(model, tensor, values) -> None:
    """Replaces a float32 constant's values; one shared with another tensor gets a buffer of its own first."""
    if sum(t.buffer == tensor.buffer for g in model.subgraphs for t in g.tensors) > 1:
        model.buffers.append(schema.BufferT())
        tensor.buffer = len(model.buffers) - 1
    model.buffers[tensor.buffer].data = np.frombuffer(np.asarray(values, np.float32).tobytes(), np.uint8)
