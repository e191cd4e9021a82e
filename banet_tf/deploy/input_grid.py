"""Every gray level of the input on the int8 grid of its normalisation, exactly.

An int8 model quantizes the normalised image `slope * x + offset` (per
channel) on one grid of 256 levels. Where the grid's step is one gray level
(`slope`), each of the 256 gray levels can land on a grid point, but only if
`offset` is a multiple of the step. mobilenet_v2's `x / 127.5 - 1` on its
range [-1, 1] has a step of 2/255 and puts every gray level half a step
between two grid points instead: int8 rounds all of them, and the
fake-quantized graph of QAT rounds them to the other side. Shifting the
normalised image by half a step (`grid_shift`) makes it exact, and the first
convolution takes the shift back (`shift_offset`): a constant on its input
is a constant on its output, except at the zero padding, whose taps then
differ by the shift (half a gray level). The torch and caffe normalisations
have one slope per channel on one per-tensor range, so a step of their grid
is not one gray level of each channel, and no shift makes them exact.

Used by the post-training int8 export (`align_input_grid`, on the
calibrated model) and by QAT (`qat.tuning.align_input_grid`, on the
fake-quantized graph).
"""

from __future__ import annotations

import re

import numpy as np

from banet_tf.deploy import flatbuffer
from banet_tf.deploy.flatbuffer import BuiltinOperator


def grid_shift(slopes: np.ndarray, offsets: np.ndarray, step: float) -> np.ndarray | None:
    """The per-channel shifts that put `slopes * x + offsets` on the grid of `step` for every integer x, or None.

    None where a slope is not one step (to 1e-5): no shift makes that exact.
    A shift is at most half a step; a zero shift means the map is exact already.
    """
    slopes, offsets = np.abs(np.asarray(slopes, np.float64)), np.asarray(offsets, np.float64)
    if step <= 0 or not np.allclose(slopes, step, rtol=1e-5, atol=0.0):
        return None
    return step * np.round(offsets / step) - offsets


def shift_offset(kernel_hwio: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """What a constant `shift[i]` on input channel i adds to each output channel of a convolution (HWIO kernel)."""
    return np.einsum("hwio,i->o", np.asarray(kernel_hwio, np.float64), np.asarray(shift, np.float64))


def describe(report: dict | None) -> str:
    """One line on the normalised image's int8 grid, from an `align_input_grid` report (None: not aligned)."""
    if report is None:
        return "the normalised image's int8 grid cannot hold each gray level exactly (left as calibrated)"
    return (f"every gray level on the int8 grid of the normalised image (shifted by {report['shift'][0]:+.5f}, "
            f"taken back in {report['compensated_in']})")


def full_input_range(calibrated_model: bytes, maps: dict[str, np.ndarray]) -> bytes:
    """The calibrated model with the input's range, and its preprocessing's maps', those of all of [0, 255].

    Calibration records the range the images span (a sample without a
    saturated pixel gives e.g. [0, 232]), and the int8 input would then clip
    every brighter pixel of a real frame. The exact ranges
    (`preprocessing_maps`) are set, not joined with the calibrated ones:
    calibration logged -1.0 as the minimum of mobilenet_v2's `x / 127.5`, a
    value that map never takes, and its [-1, 2] was a grid of 1.5 gray
    levels, where [0, 2] holds each level exactly. On seed 3 of the sample
    recipe that grid alone moved the float model's depth by 1.0 % (median).
    """
    model = flatbuffer.read(calibrated_model)
    for tensor in model.subgraphs[0].tensors:
        name = flatbuffer.tensor_name(tensor)
        quantization = tensor.quantization
        if name in maps and quantization is not None and quantization.min is not None and len(quantization.min):
            quantization.min = [float(maps[name].min())]
            quantization.max = [float(maps[name].max())]
    return flatbuffer.write(model)


def align_input_grid(calibrated_model: bytes, maps: dict[str, np.ndarray]) -> tuple[bytes, dict | None]:
    """The calibrated model with every gray level on the int8 grid of the normalised image (`input_grid`).

    The normalised image is the preprocessing's last map, made by an ADD or
    SUB of a constant and read by one CONV_2D. Its constant is moved by the
    shift, its range with it, and the convolution's bias takes the shift
    back. mobilenet_v2's `x / 127.5 - 1` on [-1, 1] becomes `x / 127.5 -
    256/255` on [-256/255, 254/255], on which each gray level is a grid
    point; without it, the int8 SUB rounds every one of them half a step.

    Returns:
        `(calibrated model, report)`; the report (`shift`, `step`, `range`,
        `compensated_in`) is None, and the model unchanged, where the model has
        no such normalisation or no shift makes it exact.
    """
    model = flatbuffer.read(calibrated_model)
    graph = model.subgraphs[0]
    codes, names = flatbuffer.op_codes(model), flatbuffer.tensor_names(graph)
    readers, producers = flatbuffer.readers(graph), flatbuffer.producers(graph)
    # The normalised image: the one map of the preprocessing that an op outside it reads.
    last = [i for i, name in enumerate(names) if name in maps and "/preprocessing" in name
            and any("/preprocessing" not in names[int(op.outputs[0])] for op in readers.get(i, []))]
    if len(last) != 1 or last[0] not in producers:
        return calibrated_model, None
    normalised, op = last[0], producers[last[0]]
    conv = readers[normalised]
    if codes[op.opcodeIndex] not in (BuiltinOperator.ADD, BuiltinOperator.SUB) or len(conv) != 1 \
            or codes[conv[0].opcodeIndex] != BuiltinOperator.CONV_2D or int(conv[0].inputs[0]) != normalised \
            or len(conv[0].inputs) < 3 or int(conv[0].inputs[2]) < 0:
        return calibrated_model, None
    offset_index = int(op.inputs[1])
    offset = graph.tensors[offset_index]
    data = model.buffers[offset.buffer].data
    if offset_index in producers or data is None or not len(data):
        return calibrated_model, None
    quantization = graph.tensors[normalised].quantization
    if quantization is None or quantization.min is None or not len(quantization.min):
        return calibrated_model, None
    low, high = float(quantization.min[0]), float(quantization.max[0])
    at_0, at_255 = maps[names[normalised]]
    step = (high - low) / 255.0
    shift = grid_shift((at_255 - at_0) / 255.0, at_0, step)
    values = flatbuffer.constant(model, offset)
    if shift is None or (values.size == 1 and not np.allclose(shift, shift[0], rtol=0.0, atol=1e-7 * step)):
        return calibrated_model, None
    moved = shift[0] if values.size == 1 else shift.reshape(values.shape)
    flatbuffer.set_constant(model, offset, values + moved if codes[op.opcodeIndex] == BuiltinOperator.ADD
                            else values - moved)
    quantization.min, quantization.max = [low + float(shift.min())], [high + float(shift.max())]
    kernel, bias = (graph.tensors[int(conv[0].inputs[k])] for k in (1, 2))
    # A TFLite CONV_2D kernel is OHWI.
    flatbuffer.set_constant(model, bias, flatbuffer.constant(model, bias) - shift_offset(
        np.transpose(flatbuffer.constant(model, kernel), (1, 2, 3, 0)), shift))
    # The layer of the kernel, `<model>/backbone_1/Conv1_1/convolution`: Conv1 (its BN folded in).
    scopes = names[int(conv[0].inputs[1])].split(";")[0].split("/")
    report = {"shift": [float(v) for v in shift], "step": step, "range": [low + float(shift.min()),
                                                                          high + float(shift.max())],
              "compensated_in": re.sub(r"_\d+$", "", scopes[-2] if len(scopes) > 1 else scopes[0])}
    return flatbuffer.write(model), report
