"""The integer-only file: int8 weights, int16 or int8 activations chosen per layer, no float op.

An NPU or DSP without float units runs a model whole only if every op
between the input and the output is integer; each float op splits the graph
and hands the work to the CPU between the parts. The int8 file keeps Eq. 3's
tail float (and, where the selection needs it, some layers), so this file is
made another way, with Google's `ai-edge-quantizer` on a float32 `.tflite`:

1. The SavedModel is traced under `banet_tf.fast.integer.integer_forms()`,
   which writes D2S, S2D and Eq. 2's softmax in forms the quantizer covers
   (it leaves DEPTH_TO_SPACE, EXP and REDUCE_MAX float).
2. Every tensor is calibrated once: its min and max over all the calibration
   images (the quantizer's default, an average of each image's range, clips
   what only some images reach).
3. w8a16 everywhere (int8 weights, int16 activations): the least error.
4. Layer groups (`layer_groups`: the backbone, each D2S branch, each
   attention, ...) are tried with int8 activations, one at a time, most
   ops first, and stay int8 while the median relative difference from the
   float32 depth on the selection images stays within 1 % (`TARGET`), under
   XNNPACK and under LiteRT's builtin kernels alike (an NPU's CPU fallback
   runs the latter, which round int8 differently): int8
   runs on integer kernels that int16 lacks on CPUs, and is the type most
   NPUs run fastest. The preprocessing (the input's consumer), Eq. 2's
   fusion and softmax, and the tail (the sigmoid and the scaling to metres)
   stay int16 (`INT16_LAYERS`): in int8 the depth would have 256 levels,
   and the attention weights 1/256 steps.
5. The input becomes uint8, scale 1, zero point 0, as the int8 file's (a
   camera frame goes in as it is): a CAST to the int16 tensor the quantizer
   made, whose scale becomes 1 (the pixels are integers, so it is exact, where
   the calibrated scale clipped what the images did not reach). The output
   stays int16, its scale set so that it spans [0, max depth] rather than
   the calibration images' range: the runtime dequantizes it.

The result has no float tensor between the input and the output
(`census`); `export.json` records the selection, the census by op and type,
and any float op left with its reason (`exceptions`).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import re
import warnings

import numpy as np
from ai_edge_quantizer import calibrator, qtyping, quantizer, recipe_manager
from ai_edge_quantizer.utils import qsv_utils

from banet_tf.deploy import flatbuffer
from banet_tf.deploy.export import convert, export_saved_model
from banet_tf.deploy.flatbuffer import TENSOR_TYPE_NAMES, BuiltinOperator, TensorType, schema
from banet_tf.deploy.forms import apply_forms
from banet_tf.deploy.scoring import predictions, relative_difference
from banet_tf.fast.integer import integer_forms
from banet_tf.models import names
from banet_tf.quiet import captured_native_output
from banet_tf.runtime.litert import KERNELS

FORMAT = "integer"
# The median relative difference from the float32 depth on the selection images that int8 groups keep
# within: half the int8 file's target, so that the file keeps within 2 % beyond those 8 images too.
TARGET = 0.01
SELECTION_IMAGES = 8
# Layers whose activations stay int16: the input's consumer, Eq. 2's fusion and softmax (an int8 softmax
# turns a step of its int8 logits into a 1/256 step of every attention weight: on one seed, the builtin
# kernels' rounding of the context pooling then moved AbsRel by 0.8), Eq. 3's sigmoid and the scaling to metres.
INT16_LAYERS = names.INT16_LAYERS
INT16_MAX = 32767


@dataclasses.dataclass
class IntegerResult:
    """The integer-only file and how it was made."""

    content: bytes
    int8_groups: list[str]
    steps: list[dict]
    census: dict[str, int]
    exceptions: list[dict]

    def report(self) -> dict:
        return {"int8_groups": self.int8_groups, "selection": self.steps, "census": self.census,
                "exceptions": self.exceptions}


def _layer(op_scope: str) -> str | None:
    """The Keras layer an op's output tensor belongs to: `model/layer_1/...` -> `layer` (None outside layers)."""
    parts = op_scope.split(";")[0].split("/")
    return re.sub(r"(_\d+)+$", "", parts[1]) if len(parts) > 2 else None


def _scopes(content: bytes) -> list[tuple[str, str]]:
    """`(op name, output tensor name)` of each op of the main subgraph, in order."""
    model = flatbuffer.read(content)
    graph = model.subgraphs[0]
    kinds = flatbuffer.op_kinds(model)
    return [(kinds[op.opcodeIndex], flatbuffer.tensor_name(graph.tensors[op.outputs[0]])) for op in graph.operators]


def layer_groups(float_content: bytes) -> dict[str, list[str]]:
    """`{group: [its op output names]}` of the float32 file, groups with the most ops first; never `INT16_LAYERS`."""
    groups: dict[str, list[str]] = {}
    for _, scope in _scopes(float_content):
        layer = _layer(scope)
        if layer is not None and layer not in INT16_LAYERS:
            groups.setdefault(names.layer_group(layer), []).append(scope)
    return dict(sorted(groups.items(), key=lambda item: -len(item[1])))


def _recipe(groups: dict[str, list[str]], int8: list[str]):
    """w8a16 everywhere, then w8a8 for the ops of the `int8` groups (the quantizer's last matching rule wins)."""
    manager = recipe_manager.RecipeManager()
    manager.add_static_config(".*", qtyping.TFLOperationName.ALL_SUPPORTED, 16, 8)
    for group in int8:
        # The quantizer's scope of an op: its output names, each followed by ";".
        pattern = "^(?:" + "|".join(re.escape(scope) for scope in groups[group]) + ");$"
        manager.add_static_config(pattern, qtyping.TFLOperationName.ALL_SUPPORTED, 8, 8)
    return manager.get_quantization_recipe()


@contextlib.contextmanager
def _quantizer_quiet():
    """Around the quantizer's calls: its progress bars, and LiteRT's warning that its calibration keeps every
    tensor (it must, to see their ranges). BANET_VERBOSE=1 shows them."""
    with captured_native_output(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*experimental_preserve_all_tensors")
        yield


def _quantize(float_content: bytes, calibration, recipe) -> bytes:
    q = quantizer.Quantizer(float_content, recipe)
    with _quantizer_quiet():
        return bytes(q.quantize(calibration, enable_progress_report=False, enable_progress_bar=False)
                     .quantized_model)


def integer_input_and_output(content: bytes, max_depth_m: float) -> bytes:
    """The quantizer's int16 input behind a CAST from uint8 (scale 1, zero point 0), and the int16 output's
    scale spanning [0, `max_depth_m`]."""
    model = flatbuffer.read(content)  # the quantizer's buffers after the flatbuffer, read in
    graph = model.subgraphs[0]
    (input_index,), (output_index,) = graph.inputs, graph.outputs
    int16_input, output = graph.tensors[input_index], graph.tensors[output_index]
    if int16_input.type != TensorType.INT16 or output.type != TensorType.INT16:
        raise ValueError(f"the quantized model's input and output are not int16 "
                         f"(types {int16_input.type} and {output.type})")
    int16_input.quantization.scale, int16_input.quantization.zeroPoint = [1.0], [0]
    # The output's scale, and that of the tensors before it that a reshape only renames (a reshape keeps
    # its input's quantization), back to the op that computes it.
    producers, kinds = flatbuffer.producers(graph), flatbuffer.op_kinds(model)
    tensor = output_index
    while True:
        graph.tensors[tensor].quantization.scale = [max_depth_m / INT16_MAX]
        graph.tensors[tensor].quantization.zeroPoint = [0]
        producer = producers.get(tensor)
        if producer is None or kinds[producer.opcodeIndex] != "RESHAPE":
            break
        tensor = producer.inputs[0]
    uint8_input = schema.TensorT()
    uint8_input.shape, uint8_input.type, uint8_input.name = list(int16_input.shape), TensorType.UINT8, \
        flatbuffer.tensor_name(int16_input)
    uint8_input.quantization = schema.QuantizationParametersT()
    uint8_input.quantization.scale, uint8_input.quantization.zeroPoint = [1.0], [0]
    buffer = schema.BufferT()
    model.buffers.append(buffer)
    uint8_input.buffer = len(model.buffers) - 1
    int16_input.name = flatbuffer.tensor_name(int16_input) + "/int16"
    graph.tensors.append(uint8_input)
    cast = schema.OperatorT()
    cast.opcodeIndex = flatbuffer.opcode_index(model, BuiltinOperator.CAST)
    cast.inputs, cast.outputs = [len(graph.tensors) - 1], [input_index]
    cast.builtinOptionsType = schema.BuiltinOptions.CastOptions
    cast.builtinOptions = schema.CastOptionsT()
    cast.builtinOptions.inDataType, cast.builtinOptions.outDataType = TensorType.UINT8, TensorType.INT16
    graph.operators.insert(0, cast)
    graph.inputs = [len(graph.tensors) - 1]
    for signature in model.signatureDefs or []:
        for entry in signature.inputs:
            if entry.tensorIndex == input_index:
                entry.tensorIndex = len(graph.tensors) - 1
    return flatbuffer.write(model)


def census(content: bytes) -> dict[str, int]:
    """`{"OP type": count}` of a `.tflite`'s ops, each by the type of its first output."""
    model = flatbuffer.read(content)
    graph = model.subgraphs[0]
    kinds = flatbuffer.op_kinds(model)
    counts = collections.Counter(f"{kinds[op.opcodeIndex]} {TENSOR_TYPE_NAMES[graph.tensors[op.outputs[0]].type]}"
                                 for op in graph.operators)
    return dict(sorted(counts.items()))


def census_line(counts: dict[str, int]) -> str:
    """`counts` (`census`) by type: "uint8 in, 180 int8 ops, 6 int16 ops, no float op"."""
    by_type = collections.Counter()
    for key, count in counts.items():
        by_type[key.split(" ")[1]] += count
    floats = by_type.pop("float32", 0) + by_type.pop("float16", 0)
    return ", ".join(f"{count} {dtype} ops" for dtype, count in sorted(by_type.items())) + \
        (f", {floats} float ops" if floats else ", no float op")


def exceptions(content: bytes) -> list[dict]:
    """The ops with a float output, each with its reason: none, or a DEQUANTIZE at the very end."""
    model = flatbuffer.read(content)
    graph = model.subgraphs[0]
    kinds = flatbuffer.op_kinds(model)
    floats = (TensorType.FLOAT32, TensorType.FLOAT16)
    found = []
    for position, op in enumerate(graph.operators):
        if graph.tensors[op.outputs[0]].type in floats:
            last = position == len(graph.operators) - 1 and kinds[op.opcodeIndex] == "DEQUANTIZE"
            found.append({"op": kinds[op.opcodeIndex], "output": flatbuffer.tensor_name(graph.tensors[op.outputs[0]]),
                          "reason": "the output in metres, for a runtime without integer outputs" if last else
                          "the quantizer does not cover this op"})
    return found


def convert_integer(float_content: bytes, representative_images, max_depth_m: float, target: float = TARGET,
                    log=print) -> IntegerResult:
    """The integer-only `.tflite` of `float_content` (a float32 file traced under `integer_forms()`).

    Args:
        float_content: The float32 `.tflite`.
        representative_images: A callable returning an iterable of (1, H, W, 3) float32 images in [0, 255]:
            calibration, and its first `SELECTION_IMAGES` for the selection.
        max_depth_m: The model's depth of a sigmoid output of 1: the output's range.
        target: The median relative difference from the float32 depth that int8 groups keep within.
        log: Receives one line per step.
    """
    images = [np.asarray(image, np.float32) for image in representative_images()]
    selection = images[:SELECTION_IMAGES]
    references = predictions(float_content, selection)
    groups = layer_groups(float_content)
    with _quantizer_quiet():
        calibration = calibrator.Calibrator(float_content, num_threads=2, qsv_update_func=qsv_utils.min_max_update)
        manager = recipe_manager.RecipeManager()
        manager.load_quantization_recipe(_recipe(groups, []))
        calibration.calibrate({"serving_default": [{"images": image} for image in images]}, manager)
    qsvs = calibration.get_model_qsvs()

    def attempt(int8):  # the worse of XNNPACK's and the builtin kernels' difference from float32
        content = integer_input_and_output(_quantize(float_content, qsvs, _recipe(groups, int8)), max_depth_m)
        return content, max(relative_difference(predictions(content, selection, kernels), references)
                            for kernels in KERNELS)

    kept: list[str] = []
    content, error = attempt(kept)
    steps = [{"tried": None, "median_relative_difference": error, "kept": True}]
    log(f"  {FORMAT}, w8a16 everywhere: median |integer - float32| / float32 {100 * error:.2f} % "
        f"on {len(selection)} calibration images")
    for group in groups:
        candidate, candidate_error = attempt([*kept, group])
        keep = candidate_error <= max(target, error)
        steps.append({"tried": group, "median_relative_difference": candidate_error, "kept": keep})
        log(f"  {FORMAT}, {group} int8 ({len(groups[group])} ops): {100 * candidate_error:.2f} %"
            + ("" if keep else " (not kept: past the target)"))
        if keep:
            kept.append(group)
            content, error = candidate, candidate_error
    return IntegerResult(content, kept, steps, census(content), exceptions(content))


def export_integer(model, chosen: dict, scratch: str, representative_images, target: float = TARGET,
                   log=print) -> IntegerResult:
    """The integer-only file of `model` with the head forms `chosen` (a `forms.choose_forms` report).

    Its SavedModel, traced under `integer_forms()`, and its float32 `.tflite` go to `scratch`; the model
    keeps `chosen`'s forms.
    """
    apply_forms(model, chosen)
    with integer_forms():
        folder = export_saved_model(model, os.path.join(scratch, FORMAT))
    return convert_integer(convert(folder, "float32"), representative_images, float(model.max_depth_m), target,
                           log)
