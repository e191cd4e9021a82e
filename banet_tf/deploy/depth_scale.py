"""The quantized depth's scale error, measured against float32 and removed where the depth becomes metres.

Rounding errors of int8 layers are not zero-mean once they pass through
ReLUs and a sigmoid: they add up to a bias (Nagel et al., "Data-Free
Quantization", 2019, section 4.2). In BANet's depth it shows as a scale:
on the sample recipe's five seeds, the int8 depth reads from 0.4 % nearer
to 0.2 % farther than the float32 depth on the training images' pixels
with ground truth, and the QAT model's converted file up to 1 % farther,
a bias that its fake-quantized graph, the one the fine-tune corrects, does
not have. Where the float model errs mostly to one side, a scale error of
x % moves AbsRel by nearly x points.

`correct_depth_scale` is the empirical bias correction of the last layer,
where it is exact and free: the depth is `max_depth * sigmoid(logits)`, a
float32 multiplication by one constant (the converter's final MUL). The
factor `exp(-mean ln(depth_q / depth_float))` over the ground-truth pixels
of training images is folded into that constant, so the corrected model has
the same ops and the same latency, and its mean log error on those pixels is
zero. `scale_of` reads the constant back.
"""

from __future__ import annotations

import numpy as np

from banet_tf.deploy import flatbuffer
from banet_tf.deploy.flatbuffer import BuiltinOperator, TensorType
from banet_tf.deploy.scoring import predictions

# Depths below this (metres) are treated as this in the log error: the sigmoid is never exactly 0,
# but its float32 log may be far below the depth range of any camera.
FLOOR_M = 1e-3


def mean_log_error(depths, references, masks=None) -> float:
    """Mean of ln(depth / reference) over the pixels of every image (those where `masks` is True, if given)."""
    logs = []
    for depth, reference, mask in zip(depths, references, [None] * len(depths) if masks is None else masks,
                                      strict=True):
        log = np.log(np.maximum(depth, FLOOR_M)) - np.log(np.maximum(reference, FLOOR_M))
        logs.append(log.ravel() if mask is None else log[mask])
    pixels = np.concatenate(logs) if logs else np.zeros(0)
    if not pixels.size:
        raise ValueError("no pixels to measure the depth's scale error on")
    return float(np.mean(pixels))


def _output_scaling(model):
    """`(graph, op)`: the MUL by one float32 constant that makes the model's output, through reshapes only."""
    graph = model.subgraphs[0]
    codes, producers = flatbuffer.op_codes(model), flatbuffer.producers(graph)
    tensor = int(graph.outputs[0])
    while tensor in producers:
        op = producers[tensor]
        code = codes[op.opcodeIndex]
        if code == BuiltinOperator.MUL:
            return graph, op
        if code != BuiltinOperator.RESHAPE:
            break
        tensor = int(op.inputs[0])
    raise ValueError("the model's output is not a multiplication by a constant (the scaling to metres), "
                     "so its depth scale cannot be corrected")


def _scale_constant(model):
    """The index of the scalar float32 constant tensor that the output's MUL multiplies by."""
    graph, op = _output_scaling(model)
    for index in map(int, op.inputs):
        tensor = graph.tensors[index]
        data = model.buffers[tensor.buffer].data
        if tensor.type == TensorType.FLOAT32 and data is not None and len(data) == 4:
            return index
    raise ValueError("the model's final multiplication has no scalar float32 constant to correct")


def scale_of(content: bytes) -> float:
    """The constant that the model's float32 output is multiplied by last (`max_depth` times any correction)."""
    model = flatbuffer.read(content)
    return float(flatbuffer.constant(model, model.subgraphs[0].tensors[_scale_constant(model)]).ravel()[0])


def scaled(content: bytes, factor: float) -> bytes:
    """`content` with its output multiplied by `factor`: the same ops, the final constant scaled.

    A constant shared with another tensor gets a buffer of its own first, so
    that nothing else changes.
    """
    if not (np.isfinite(factor) and factor > 0):
        raise ValueError(f"a depth scale factor must be finite and > 0, got {factor}")
    model = flatbuffer.read(content)
    index = _scale_constant(model)
    tensor = model.subgraphs[0].tensors[index]
    flatbuffer.set_constant(model, tensor, flatbuffer.constant(model, tensor) * factor)
    return flatbuffer.write(model)


def correct_depth_scale(content: bytes, images, references, masks=None) -> tuple[bytes, dict]:
    """The quantized model `content` with the mean log error of its depth against `references` removed.

    Args:
        content: A `.tflite` whose depth is a float32 multiplication by a constant (every BANet export).
        images: (1, H, W, 3) float32 images in [0, 255] of the training split, never the evaluation split.
        references: The float model's depth of each image.
        masks: For each image, the (H, W) pixels to measure on: those with ground truth. The sky and
            whatever else has none are not depth the model was trained on, and their error differs.

    Returns:
        `(corrected content, report)`; the report has the `factor`, the
        `mean_log_error` before and after (its exponent minus one is the
        relative scale error), the number of `images` and of `pixels` measured.
    """
    before = mean_log_error(predictions(content, images), references, masks)
    corrected = scaled(content, float(np.exp(-before)))
    after = mean_log_error(predictions(corrected, images), references, masks)
    pixels = sum(np.size(r) for r in references) if masks is None else sum(np.count_nonzero(m) for m in masks)
    return corrected, {"factor": float(np.exp(-before)), "mean_log_error": {"before": before, "after": after},
                       "images": len(references), "pixels": int(pixels)}


def describe(report: dict) -> str:
    """One line: the factor and the scale error it removed."""
    # Rounded first, so that a remainder of -1e-8 % does not print as "-0.000 %".
    before, after = (round(100 * float(np.expm1(report["mean_log_error"][k])), 3) + 0.0 for k in ("before", "after"))
    return (f"depth scale x{report['factor']:.5f}: the mean scale error against float32 on {report['images']} "
            f"training images was {before:+.2f} %, now {after:+.3f} %")
