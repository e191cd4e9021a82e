"""int8 that scores like float: the float-layer selection, the input's full range, the per-layer errors.

The depth is `sigmoid(sum_i A_i f_i)` (Eq. 3), so a logit error of 0.05 is
a 5 % depth error near the camera, and the feature maps `f_i` span tens of
logits: 256 levels over such a range are too coarse for some trained models
and fine for others. `select_float` therefore measures the int8 model
against the float32 one on calibration images and, while their median
relative depth difference is above `INT8_TARGET`, keeps float the next of
`FLOAT_CANDIDATES`: the D2S map stacks first (one int8 scale shared by five
stages' maps), then the feature modules' 1x1 convolutions from the coarsest
stage, whose outputs have the widest ranges (their kernels stay int8:
`dynamic_range_convolutions`). `layer_errors` gives the
QuantizationDebugger's per-layer error of the result, for the parity report.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import re
import warnings

import numpy as np
import tensorflow as tf
from ai_edge_litert.interpreter import Interpreter, OpResolverType
from tensorflow.lite.python.util import modify_model_io_type

from banet_tf import internals
from banet_tf.deploy import flatbuffer, input_grid, output_ranges
from banet_tf.deploy.flatbuffer import BuiltinOperator, TensorType
from banet_tf.deploy.scoring import predictions, relative_difference
from banet_tf.models.names import INT8_FLOAT_CANDIDATES, INT8_FLOAT_LAYERS
from banet_tf.quiet import deprecated_interpreter_warning, native_output
from banet_tf.runtime.litert import interpreter_of, op_details

# The float tail of every int8 model, and what `select_float` may keep float besides, both named by
# the model (the softmax also stays where XNNPACK runs it: XNNPACK does not take the int8 SOFTMAX op,
# which falls back to LiteRT's reference kernels).
FLOAT_CANDIDATES = INT8_FLOAT_CANDIDATES
# The median relative difference of int8 depth from float32 depth that `select_float` aims at, and
# the least part of it that a group kept float must remove to stay float.
INT8_TARGET = 0.02
MIN_GAIN = 0.05
# Calibration images that `select_float` compares int8 with float32 on, and that `layer_errors` runs.
SELECTION_IMAGES = 16
LAYER_ERROR_IMAGES = 4


@contextlib.contextmanager
def _debugger_quiet():
    """Around every QuantizationDebugger call: its Python prints, the converter's native notices and the
    `tf.lite.Interpreter` deprecation warning of the interpreters it builds itself stay off the terminal."""
    with contextlib.redirect_stdout(io.StringIO()), native_output(), deprecated_interpreter_warning():
        yield


def _op_outputs(float_content: bytes) -> list[str]:
    """Output tensor names of the float32 model's ops, in order, the model's outputs last."""
    interpreter = interpreter_of(model_content=float_content)
    names = {t["index"]: t["name"] for t in interpreter.get_tensor_details()}
    outputs = [names[o["index"]] for o in interpreter.get_output_details()]
    inner = [names[i] for op in op_details(interpreter) for i in op["outputs"] if names[i] not in outputs]
    return inner + outputs


def _of_layers(op_outputs: list[str], layer_pattern: str) -> list[str]:
    """The op outputs of the layers whose names match `layer_pattern`."""
    # An op's output is named after its layer's scope, e.g. `<model>/attention_1/Exp`.
    scope = re.compile(rf"/(?:{layer_pattern})(?:_\d+)?/")
    return [name for name in op_outputs if scope.search(name)]


def _float_tail(op_outputs: list[str]) -> list[str]:
    """The op outputs kept float in int8: those of `INT8_FLOAT_LAYERS`, and the model's output (the last)."""
    tail = _of_layers(op_outputs[:-1], "|".join(map(re.escape, INT8_FLOAT_LAYERS)))
    return tail + op_outputs[-1:]


@dataclasses.dataclass
class Int8Report:
    """What `convert_int8` did: `selection`, each step of `select_float` (the first, everything int8 but the
    float tail, keeps its `"content"` for a side-by-side latency); `own_ranges`, the outputs put on their own
    range (`output_ranges`); `input_grid`, `align_input_grid`'s report; `layer_errors`, `layer_errors`'s."""

    selection: list[dict]
    own_ranges: list[dict]
    input_grid: dict | None
    layer_errors: list[dict]

    @property
    def float_groups(self) -> list[str]:
        """The candidate groups the result keeps float."""
        return selected(self.selection)["float_groups"]

    def take_all_int8(self) -> bytes | None:
        """The all-int8 model's content, where the selection kept something float (else None); the report
        keeps it no longer (it is not written to `export.json`)."""
        first = self.selection[0].pop("content", None)
        return None if selected(self.selection) is self.selection[0] else first


def convert_int8(converter, representative_images, float_content, select, target) -> tuple[bytes, Int8Report]:
    """The int8 file of a calibrating converter (`conversion.make_converter(..., "int8", ...)`): the float-layer
    selection (`select_float`), the input's full range and grid, the own output ranges (see the module)."""
    images = [np.asarray(image, np.float32) for image in itertools.islice(representative_images(), SELECTION_IMAGES)]
    op_outputs = _op_outputs(float_content)
    # Calibrated once; each quantization below reuses the ranges. The debug dataset serves `layer_errors`.
    with _debugger_quiet():
        debugger = tf.lite.experimental.QuantizationDebugger(
            converter=converter, debug_dataset=lambda: ([image] for image in images[:LAYER_ERROR_IMAGES]),
            debug_options=tf.lite.experimental.QuantizationDebugOptions(
                denylisted_nodes=_float_tail(op_outputs)),
        )
    maps = preprocessing_maps(float_content)
    full_range = input_grid.full_input_range(debugger.calibrated_model, maps)
    debugger.calibrated_model, grid = input_grid.align_input_grid(full_range, maps)
    ranges = output_ranges.calibrated_ranges(debugger.calibrated_model)
    steps = select_float(debugger, float_content, images, ranges,
                         candidates=FLOAT_CANDIDATES if select else (), target=target, op_outputs=op_outputs)
    content = selected(steps)["content"]
    own = selected(steps)["own_ranges"]
    for step in steps:
        step.pop("own_ranges")
    for step in steps[1:]:  # the all-int8 model (the first step) stays, for a side-by-side latency
        step.pop("content")
    return content, Int8Report(steps, own, grid, layer_errors(debugger, ranges))


def preprocessing_maps(float_content: bytes) -> dict[str, np.ndarray]:
    """`{tensor name: (2, channels) values at gray levels 0 and 255}` of the input and the preprocessing's maps.

    The preprocessing is a per-channel affine map, so two constant images give
    each of its maps' exact range and, per channel, its slope and offset.
    """
    # Every tensor kept readable (the debugging option LiteRT warns about, used here on purpose), and
    # no delegate, which would leave the tensors inside its partition unwritten.
    with warnings.catch_warnings(), native_output():
        warnings.filterwarnings("ignore", message=r".*experimental_preserve_all_tensors", category=UserWarning)
        interpreter = Interpreter(model_content=float_content, experimental_preserve_all_tensors=True,
                                  experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
        interpreter.allocate_tensors()
    source = interpreter.get_input_details()[0]
    maps: dict[str, list[np.ndarray]] = {}
    for value in (0.0, 255.0):
        interpreter.set_tensor(source["index"], np.full(source["shape"], value, np.float32))
        interpreter.invoke()
        for detail in interpreter.get_tensor_details():
            if detail["index"] == source["index"] or ("/preprocessing" in detail["name"]
                                                      and len(detail["shape"]) == len(source["shape"])):
                tensor = interpreter.get_tensor(detail["index"])
                maps.setdefault(detail["name"], []).append(tensor.reshape(-1, tensor.shape[-1])[0])
    return {name: np.stack(pair) for name, pair in maps.items()}


def _quantize(debugger, denylisted_nodes: list[str], ranges: dict) -> tuple[bytes, list[dict]]:
    """The calibrated model quantized with these nodes kept float: uint8 RGB in, float32 metres out.

    A convolution kept float gets int8 weights all the same (`dynamic_range_convolutions`), and a
    convolution's or fully connected layer's int8 output that only float ops read, its own range
    from `ranges` (`output_ranges.calibrated_ranges` of the debugger's calibrated model).

    Returns:
        `(model, the outputs put on their own range)`.
    """
    with _debugger_quiet():
        debugger.options = tf.lite.experimental.QuantizationDebugOptions(denylisted_nodes=denylisted_nodes)
        content = debugger.get_nondebug_quantized_model()
    content, own = output_ranges.own_output_ranges(content, ranges)
    # uint8 RGB in (scale 1, zero point 0: the [0, 255] frame as it is), float32 metres out.
    return dynamic_range_convolutions(bytes(modify_model_io_type(content, tf.uint8, tf.float32))), own


def dynamic_range_convolutions(content: bytes) -> bytes:
    """`content` with each float CONV_2D's kernel in int8, per output channel (symmetric, 127 levels a side).

    A CONV_2D with float input and an int8 kernel is LiteRT's dynamic-range
    ("hybrid") convolution: the input is quantized on the fly and the output
    is float. What the float-layer selection keeps float is a convolution's
    output, whose 256 levels were too coarse; its kernel need not be, and in
    int8 it is a quarter of the size and runs on int8 kernels. Measured on
    the sample recipe's seed 1, with the feature modules' stage-5 1x1 conv:
    the same deltas to 0.02 point, 7.4 MB against 11.3 MB, and faster.
    """
    model = flatbuffer.read(content)
    codes = flatbuffer.op_codes(model)
    for graph in model.subgraphs:
        for op in graph.operators:
            if codes[op.opcodeIndex] != BuiltinOperator.CONV_2D:
                continue
            inputs, kernel = graph.tensors[op.inputs[0]], graph.tensors[op.inputs[1]]
            buffer = model.buffers[kernel.buffer]
            if inputs.type != TensorType.FLOAT32 or kernel.type != TensorType.FLOAT32 \
                    or buffer.data is None:
                continue
            weights = np.frombuffer(bytes(bytearray(buffer.data)), np.float32).reshape(kernel.shape)  # OHWI
            scale = np.maximum(np.abs(weights).reshape(weights.shape[0], -1).max(axis=1), 1e-30) / 127.0
            values = np.clip(np.round(weights / scale[:, None, None, None]), -127, 127).astype(np.int8)
            buffer.data = np.frombuffer(values.tobytes(), np.uint8)
            kernel.type = TensorType.INT8
            quantization = flatbuffer.schema.QuantizationParametersT()
            quantization.scale = scale.astype(np.float32).tolist()
            quantization.zeroPoint = [0] * weights.shape[0]
            quantization.quantizedDimension = 0
            kernel.quantization = quantization
    return flatbuffer.write(model)


def select_float(debugger, float_content: bytes, images, ranges: dict, candidates=FLOAT_CANDIDATES,
                 target: float = INT8_TARGET, op_outputs: list[str] | None = None) -> list[dict]:
    """Keeps float, one candidate group at a time, what the int8 model needs to match the float32 one.

    Starts from everything int8 but the float tail. While the median relative
    difference of the int8 depth from the float32 depth on `images` is above
    `target`, tries the next candidate group (a name and a regular expression
    on layer names) that the model has, and keeps it float if that brings the
    difference down by at least `MIN_GAIN` of its value: a group that does not
    help is not worth its latency. The first group that brings it down by
    less is tried once more, together with each next group until one pair
    is kept: on seed 3 of the sample recipe the map stacks alone gained
    4.8 %, and the stage-5 feature conv, which feeds them, can only help
    with them float.
    `ranges`: the calibrated ranges (`output_ranges.calibrated_ranges`) that
    `_quantize` gives the outputs only float ops read. `op_outputs`: the
    float32 model's op outputs (`_op_outputs`), if already at hand.

    Returns:
        One dict per step: `"tried"` (the groups in words, None for the
        first), `"groups"` (their names: the group, after a pending one),
        `"kept"`, `"float_groups"` (the groups kept float after the step),
        `"nodes"` (ops kept float, the tail included),
        `"median_relative_difference"` (of the step's model), `"own_ranges"`
        (its outputs put on their own range, `_quantize`) and `"content"`
        (that model). The result is the last step whose group was kept
        (`selected`).
    """
    op_outputs = op_outputs or _op_outputs(float_content)
    references = predictions(float_content, images)
    denylist = _float_tail(op_outputs)
    steps = [{"tried": None, "groups": [], "kept": True, "float_groups": [], "nodes": len(denylist),
              **_measured(debugger, denylist, ranges, images, references)}]
    best = steps[0]
    # Groups that brought the difference down, but by less than MIN_GAIN: tried again with the next group
    # (a feature conv kept float helps only once the stack it feeds is float too).
    pending_names, pending_nodes = [], []
    for name, pattern in candidates:
        if best["median_relative_difference"] <= target:
            break
        own = [n for n in _of_layers(op_outputs, pattern) if n not in denylist and n not in pending_nodes]
        if not own:
            continue
        names, nodes = pending_names + [name], pending_nodes + own
        step = {"tried": " + ".join(names), "groups": names, "nodes": len(denylist) + len(nodes),
                **_measured(debugger, denylist + nodes, ranges, images, references)}
        difference = step["median_relative_difference"]
        step["kept"] = kept = difference < (1 - MIN_GAIN) * best["median_relative_difference"]
        step["float_groups"] = best["float_groups"] + names if kept else list(best["float_groups"])
        steps.append(step)
        if kept:
            denylist, best = denylist + nodes, step
            pending_names, pending_nodes = [], []
        elif difference < best["median_relative_difference"] and not pending_names:
            pending_names, pending_nodes = names, nodes
    if best is not steps[-1]:  # the debugger's options follow the result, for `layer_errors`
        _quantize(debugger, denylist, ranges)
    return steps


def _measured(debugger, denylist: list[str], ranges: dict, images, references) -> dict:
    """The int8 model with `denylist` kept float: its median relative difference from `references`, its
    outputs put on their own range, and its content (a step of `select_float`)."""
    content, moved = _quantize(debugger, denylist, ranges)
    return {"median_relative_difference": relative_difference(predictions(content, images), references),
            "own_ranges": moved, "content": content}


def selected(steps: list[dict]) -> dict:
    """The step of `select_float` that is its result: the last whose group was kept."""
    return [step for step in steps if step["kept"]][-1]


def layer_errors(debugger, ranges: dict, top: int = 10) -> list[dict]:
    """The quantized tensors with the largest error against float, from the QuantizationDebugger.

    Each op is run on the int8 model's own inputs and compared with the same
    op in float on those inputs dequantized, so an error is the op's own, not
    accumulated. `rmse_over_std` (the error against the float tensor's spread)
    ranks them: rounding costs about 0.29 scale steps of RMSE, so a tensor whose
    spread is few steps (a small map in a wide stack, a range stretched by
    outliers) stands out. The float reference of an op with a fused ReLU or
    ReLU6 is taken clipped to the quantized range, as its activation would.
    `ranges`: the calibrated ranges, as `_quantize` takes them.
    """
    def reference(float_values, quantized, scale, zero_point):
        info = np.iinfo(quantized.dtype)
        return np.clip(float_values, (info.min - zero_point) * scale, (info.max - zero_point) * scale)

    def rmse(float_values, quantized, scale, zero_point):
        error = (quantized.astype(np.float64) - zero_point) * scale - reference(float_values, quantized, scale,
                                                                                zero_point)
        return float(np.sqrt(np.mean(error**2)))

    def spread(float_values, quantized, scale, zero_point):
        return float(np.std(reference(float_values, quantized, scale, zero_point)))

    options = debugger.options
    with _debugger_quiet():
        # Tensors without statistics (e.g. of ops kept float) average an empty list in the debugger.
        warnings.filterwarnings("ignore", message="Mean of empty slice", category=RuntimeWarning)
        debugger.options = tf.lite.experimental.QuantizationDebugOptions(
            denylisted_nodes=options.denylisted_nodes,
            layer_direct_compare_metrics={"rmse": rmse, "std": spread, "scale": lambda f, q, s, z: float(s)})
        # The debugger's own quantization, with the same outputs on their own range as the exported file
        # (the debugger has no public way to take a model other than its own).
        content, _ = output_ranges.own_output_ranges(debugger.quant_model, ranges)
        internals.rerun_quantization_debugger(debugger, tf.lite.Interpreter, content)
    rows = []
    for name, metrics in debugger.layer_statistics.items():
        rmse, std, scale = (float(metrics[key]) for key in ("rmse", "std", "scale"))
        if not (np.isfinite(rmse) and np.isfinite(std) and std > 0 and scale > 0):
            continue
        tensor = re.sub(r"^NumericVerify/", "", name).split(";")[0]
        rows.append({"tensor": re.sub(r":\d+$", "", tensor), "rmse": float(rmse), "std": float(std),
                     "scale": float(scale), "rmse_over_scale": float(rmse / scale),
                     "rmse_over_std": float(rmse / std)})
    with _debugger_quiet():
        debugger.options = options
    return sorted(rows, key=lambda row: -row["rmse_over_std"])[:top]
