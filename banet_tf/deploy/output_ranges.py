"""int8 outputs that only float ops read, each on its own calibrated range instead of a shared one.

TFLite's int8 CONCATENATION takes its inputs on its output's scale, so the
quantizer gives every tensor that feeds one concatenation the same scale, and
carries it back through the ops that only move values (depth-to-space,
reshapes) to the convolutions that make them. BANet's D2S map stacks
concatenate five stages' maps, so each stage's 1x1 convolution got the
scale of its role's widest stage. Where the float-layer selection keeps the
stacks float, nothing needs that shared scale any more, but the quantizer
keeps it: on seed 1 of the sample recipe, the stage-1 map convolutions'
outputs were on a grid 5.6 to 7.3 times coarser than their own range, and
had the largest per-layer errors of the model (RMSE 0.094 of their spread).

`own_output_ranges` edits the quantized file: an int8 output of a
convolution or a fully connected layer (which requantize their accumulator
to whatever output scale they are given) that reaches only DEQUANTIZE
(or NumericVerify, or SHAPE), through moves of its values, gets
the scale and zero point of its own calibrated range, and so do the moves.
Only a narrower range is taken: nothing that was inside the grid is clipped.
"""

from __future__ import annotations

import numpy as np

from banet_tf.deploy import flatbuffer
from banet_tf.deploy.flatbuffer import TensorType

# Ops that move int8 values without requantizing them (their input and output share one scale), and
# the ops whose int8 output scale is free: LiteRT computes their requantization from it when it
# prepares the model.
MOVES = ("RESHAPE", "DEPTH_TO_SPACE", "SPACE_TO_DEPTH", "TRANSPOSE")
REQUANTIZING = ("CONV_2D", "DEPTHWISE_CONV_2D", "FULLY_CONNECTED")
# Readers that take an int8 tensor back to float: DEQUANTIZE, and the QuantizationDebugger's
# NumericVerify, which compares it dequantized with the float op's output.
DEQUANTIZING = ("DEQUANTIZE", "NumericVerify")
# Readers of a tensor's shape alone.
SHAPE_READERS = ("SHAPE",)


def calibrated_ranges(calibrated_model: bytes) -> dict[str, tuple[float, float]]:
    """`{tensor name: (min, max)}` that calibration recorded in a calibrated float model."""
    graph = flatbuffer.read(calibrated_model).subgraphs[0]
    ranges = {}
    for name, tensor in zip(flatbuffer.tensor_names(graph), graph.tensors, strict=True):
        quantization = tensor.quantization
        if quantization is not None and quantization.min is not None and len(quantization.min) == 1:
            ranges[name] = (float(quantization.min[0]), float(quantization.max[0]))
    return ranges


def int8_grid(low: float, high: float) -> tuple[float, int]:
    """`(scale, zero point)` of int8 on [low, high] widened to hold 0, as TFLite's quantizer sets them."""
    low, high = min(low, 0.0), max(high, 0.0)
    if not high > low:
        raise ValueError(f"an int8 range needs max > min, got [{low}, {high}]")
    scale = (high - low) / 255.0
    return scale, int(np.clip(np.round(-128 - low / scale), -128, 127))


def own_output_ranges(content: bytes, ranges: dict[str, tuple[float, float]]) -> tuple[bytes, list[dict]]:
    """`content` with each convolution's int8 output that only float ops read on its own range (`ranges`).

    Returns:
        `(model, changed)`: one dict per output moved, with `tensor` (its
        name), `scale` (before) and `own_scale` (after), in graph order.
    """
    model = flatbuffer.read(content)
    graph = model.subgraphs[0]
    kinds, names, readers = flatbuffer.op_kinds(model), flatbuffer.tensor_names(graph), flatbuffer.readers(graph)
    outputs = {int(index) for index in graph.outputs}
    # In the QuantizationDebugger's model an int8 tensor's name has a suffix, and the float tensor that
    # its NumericVerify compares it with has the calibrated one.
    calibrated_name = {int(op.inputs[0]): names[int(op.inputs[1])] for op in graph.operators
                       if kinds[op.opcodeIndex] == "NumericVerify"}

    def float_read(index) -> list[int] | None:
        """The tensors that share `index`'s scale through moves, if only dequantizing ops read them all."""
        found = [index]
        if index in outputs or not readers.get(index):
            return None
        for op in readers[index]:
            kind = kinds[op.opcodeIndex]
            if kind in MOVES and int(op.inputs[0]) == index:
                further = float_read(int(op.outputs[0]))
                if further is None:
                    return None
                found += further
            elif kind not in DEQUANTIZING + SHAPE_READERS:
                return None
        return found

    changed = []
    for op in graph.operators:
        if kinds[op.opcodeIndex] not in REQUANTIZING:
            continue
        index = int(op.outputs[0])
        tensor, name = graph.tensors[index], calibrated_name.get(index, names[index])
        quantization = tensor.quantization
        if tensor.type != TensorType.INT8 or name not in ranges or quantization is None \
                or quantization.scale is None or len(quantization.scale) != 1:
            continue
        scale, zero_point = float(quantization.scale[0]), int(quantization.zeroPoint[0])
        own_scale, own_zero_point = int8_grid(*ranges[name])
        low, high = ((limit - own_zero_point) * own_scale for limit in (-128, 127))
        if not own_scale < scale * (1 - 1e-6) \
                or low < (-128 - zero_point) * scale - 1e-6 or high > (127 - zero_point) * scale + 1e-6:
            continue  # not narrower, or not inside the grid it had
        shared = float_read(index)
        if shared is None:
            continue
        for member in shared:
            graph.tensors[member].quantization.scale = [own_scale]
            graph.tensors[member].quantization.zeroPoint = [own_zero_point]
        changed.append({"tensor": name, "scale": scale, "own_scale": own_scale})
    return flatbuffer.write(model), changed


def describe(changed: list[dict]) -> str:
    """One line for the export: how many outputs moved to their own range, and how much finer."""
    if not changed:
        return "no int8 output that only float ops read was on a shared range"
    finest = max(row["scale"] / row["own_scale"] for row in changed)
    return (f"{len(changed)} int8 convolution outputs that only float ops read put on their own calibrated "
            f"range (up to {finest:.1f}x finer than the range they shared)")
