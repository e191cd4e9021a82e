"""QAT's fake-quantized graph is the graph the converter writes, so that fine-tuning corrects the deployed error.

tfmot turns `tf.keras` into tf_keras for its whole process, so the check
runs in a process of its own (`CHECK` below), on a small BANet-Full whose D2S
map stacks are kept float, as the int8 export's float-layer selection keeps
them on most trained models.
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHECK = r"""
import json, os, re, sys
os.environ["TF_USE_LEGACY_KERAS"] = "1"
import numpy as np, tensorflow as tf, tf_keras
from ai_edge_litert.interpreter import Interpreter, OpResolverType
from banet_tf.deploy import qat
from banet_tf.deploy.qat import rewrite
from banet_tf.deploy.int8 import FLOAT_CANDIDATES
from banet_tf.runtime.litert import op_details
from banet_tf.models.estimator import build_banet

stacks = dict(FLOAT_CANDIDATES)["D2S map stacks"]
model = build_banet("full", "mobilenet_v2", (64, 96), max_depth=80.0)
tk_model = rewrite.to_tf_keras(model, affine=True)
rng = np.random.default_rng(0)
images = [rng.uniform(0, 255, (1, 64, 96, 3)).astype(np.float32) for _ in range(4)]
qat_model = qat.quantize_model(tk_model, stacks)
qat.initialise_ranges(tk_model, qat_model, images)  # the activations' ranges and the kernels'
grid = qat.align_input_grid(tk_model, qat_model)  # every gray level on the normalisation's int8 grid
depthwise = {}
for layer in qat_model.layers:
    inner = getattr(layer, "layer", None)
    if isinstance(inner, tf_keras.layers.DepthwiseConv2D):
        ranges = [v for v in layer.weights if v.name.split("/")[-1].startswith("depthwise_kernel_min")]
        if ranges:  # none for a layer kept float
            depthwise[inner.name] = [int(ranges[0].shape[0]), int(np.prod(inner.depthwise_kernel.shape[2:]))]
# Every activation range is the float model's own min and max over the calibration images (0 included),
# observed here on the Keras 3 model, independently of the tf_keras rebuild that set them.
import keras
range_variables = qat.tuning._activation_range_variables(qat_model)
top = {layer.name for layer in model.layers}  # the head's layers (the backbone's sit inside its own model)
observed = [n for n in range_variables if n in top and n != qat.tuning.PREPROCESSING]
probe = keras.Model(model.inputs, [model.get_layer(n).output for n in observed])
outputs = [probe(x, training=False) for x in images]
range_errors = []
for i, name in enumerate(observed):
    low = min(0.0, min(float(np.min(o[i])) for o in outputs))
    high = max(0.0, max(float(np.max(o[i])) for o in outputs))
    for variable in range_variables[name]:
        want = low if variable.name.split(":")[0].endswith("_min") else high
        range_errors.append(float(np.max(np.abs(variable.numpy() - want))) / max(1.0, abs(want)))
input_range = sorted(float(v.numpy().max()) for v in range_variables["__input__"])
# Calibration images darker than 255 leave the input normalisation's range at all of [0, 255]'s.
narrow = qat.quantize_model(tk_model, stacks)
qat.initialise_ranges(tk_model, narrow, [0.5 * x for x in images])
low, high = (float(v.numpy().min()) for v in qat.tuning._activation_range_variables(narrow)["preprocessing"])
pins = qat.align_input_grid(tk_model, narrow)["range_variables"]
batches = tf.data.Dataset.from_tensors({"image": images[0][0] * 0.5, "depth": tf.ones((64, 96, 1)),
                                        "mask": tf.ones((64, 96, 1))}).batch(1).repeat()
def range_change(fixed):
    before = [(v, v.numpy()) for v, _ in qat.range_pins(narrow)]
    qat.fine_tune(narrow, batches, None, 2, 1e-6, log_every=2, teacher=tk_model, fixed_ranges=fixed)
    return max(float(np.max(np.abs(v.numpy() - value))) for v, value in before)
# With the input's range alone pinned, the fine-tune keeps the aligned range, where its moving average
# would narrow it to the batches' range, and the other ranges follow the batches' moving average; with
# every range pinned (`--ranges calibrated`), none moves.
moving_range_change = range_change(pins)
kept_range = sorted(float(v.numpy().max()) for v, _ in pins)
calibrated_range_change = range_change(qat.range_pins(narrow))
# The shift taken back by the first convolution's BN: the float model computes the same function
# (away from the zero padding of the last row and column).
shifted = rewrite.to_tf_keras(model, affine=True)
qat.shift_input_normalisation(shifted.get_layer("preprocessing"), shifted.get_layer("Conv1"),
                              shifted.get_layer("bn_Conv1"), np.asarray(grid["shift"], np.float32))
first = [tf_keras.Model(m.input, m.get_layer("bn_Conv1").output)(images[0]).numpy()[0, :-1, :-1]
         for m in (tk_model, shifted)]

content = qat.convert_qat(qat_model, (64, 96))
interpreter = Interpreter(model_content=content)
interpreter.allocate_tensors()
tensors = {t["index"]: t for t in interpreter.get_tensor_details()}
ops = op_details(interpreter)
produced = {i for op in ops for i in op["outputs"]}
attention_filters, stack_concatenations = [], []
for op in ops:
    out = tensors[op["outputs"][0]]
    name = out["name"].split(";")[0]
    if op["op_name"] == "CONV_2D" and re.search(r"/quant_(forward|backward)_attention/", out["name"]):
        attention_filters.append(op["inputs"][1] not in produced)
    if op["op_name"] == "CONCATENATION" and re.search(r"/quant_d2s_[a-z]+_local_planes/", name):
        stack_concatenations.append(out["dtype"].__name__)
inp = interpreter.get_input_details()[0]
# Every gray level, through the converted model's normalisation, against x / 127.5 - 1 plus the shift.
levels = (np.arange(64 * 96 * 3) % 256).reshape(1, 64, 96, 3).astype(np.uint8)
debug = Interpreter(model_content=content, experimental_preserve_all_tensors=True,
                    experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
debug.allocate_tensors()
debug.set_tensor(debug.get_input_details()[0]["index"], levels)
debug.invoke()
normalised = next(t for t in debug.get_tensor_details() if "/quant_preprocessing/" in t["name"].split(";")[0]
                  and list(t["shape"]) == [1, 64, 96, 3])
scale, zero_point = normalised["quantization"]
grid_error = float(np.max(np.abs((debug.get_tensor(normalised["index"]).astype(np.float64) - zero_point) * scale
                                 - (levels / 127.5 - 1 + np.asarray(grid["shift"])))))
ratios = []
for x in images:
    interpreter.set_tensor(inp["index"], np.clip(np.round(x), 0, 255).astype(np.uint8))
    interpreter.invoke()
    deployed = interpreter.get_tensor(interpreter.get_output_details()[0]["index"]).reshape(-1)
    simulated = qat_model(x, training=False).numpy().reshape(-1)
    ratios.append(np.log(deployed / simulated))
ratios = np.concatenate(ratios)
print(json.dumps({"range_errors": range_errors, "ranges_checked": len(observed), "input_range": input_range,
                  "depthwise": depthwise, "attention_filters_constant": attention_filters,
                  "stack_concatenations": stack_concatenations, "preprocessing_range": sorted([low, high]),
                  "grid": {k: v for k, v in grid.items() if k != "range_variables"}, "grid_error": grid_error,
                  "kept_range": kept_range, "calibrated_range_change": calibrated_range_change,
                  "moving_range_change": moving_range_change,
                  "shifted_first_layer_error": float(np.max(np.abs(first[1] - first[0]))),
                  "first_layer_scale": float(np.max(np.abs(first[0]))),
                  "median_relative_difference": float(np.median(np.abs(np.expm1(ratios)))),
                  "bias": float(np.mean(ratios))}))
"""


@pytest.fixture(scope="module")
def fidelity():
    result = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=900, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": ROOT})
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_depthwise_kernels_are_fake_quantized_per_output_channel(fidelity):
    # tfmot's own depthwise quantizer has one range (the depth multiplier axis); the converter one per channel.
    assert fidelity["depthwise"], "no depthwise convolution found"
    for name, (ranges, channels) in fidelity["depthwise"].items():
        assert ranges == channels > 1, name


@pytest.mark.slow
def test_attention_kernels_are_folded_constants_in_the_qat_model(fidelity):
    # Fake-quantized one by one, the kernels were int8 tensors assembled at run time by requantizing
    # concatenations, an error (and work) that the fake-quantized graph does not have.
    assert fidelity["attention_filters_constant"] and all(fidelity["attention_filters_constant"])


@pytest.mark.slow
def test_float_map_stacks_stay_float_in_the_qat_model(fidelity):
    # With the stage convolutions' outputs fake-quantized, the converter carried their scales through
    # depth-to-space and quantized the concatenation at stage 1's scale, clipping the coarse stages.
    assert fidelity["stack_concatenations"] == ["float32"] * 3


@pytest.mark.slow
def test_the_converted_qat_model_computes_its_fake_quantized_graph(fidelity):
    # The two differ by the rounding of int8 kernels against fake quantization, never by a systematic
    # scale: a clipped concatenation showed as a bias of about 1 % in the depth.
    assert fidelity["median_relative_difference"] < 0.01, fidelity
    assert abs(fidelity["bias"]) < 0.002, fidelity


@pytest.mark.slow
def test_the_input_normalisation_keeps_the_range_of_every_input_value(fidelity):
    # As in the post-training int8 model: calibration images need not reach 255, a real frame does.
    # mobilenet_v2's normalisation maps [0, 255] to [-1, 1].
    assert fidelity["preprocessing_range"] == pytest.approx([-1.0, 1.0], abs=1e-6)



@pytest.mark.slow
def test_fake_quant_ranges_start_at_the_float_models_calibrated_ranges(fidelity):
    # tfmot starts each at [-6, 6]; a PTQ-like start is the float model's range on the calibration images.
    assert fidelity["ranges_checked"] >= 20  # the head's
    assert max(fidelity["range_errors"]) < 1e-4, fidelity["range_errors"]
    assert fidelity["input_range"] == [0.0, 255.0]


@pytest.mark.slow
def test_every_gray_level_lands_on_the_int8_grid_of_the_input_normalisation(fidelity):
    # mobilenet_v2's x / 127.5 - 1 on [-1, 1] puts every gray level on a rounding tie of its 2/255 grid;
    # shifted by half a step, the converted model's normalised input is exact for all 256 levels.
    assert fidelity["grid"]["step"] == pytest.approx(2 / 255, rel=1e-5)
    assert [abs(v) for v in fidelity["grid"]["shift"]] == pytest.approx([1 / 255] * 3, rel=1e-4)
    assert fidelity["grid"]["compensated_in"] == "bn_Conv1"
    assert fidelity["grid_error"] < 1e-6, fidelity["grid_error"]


@pytest.mark.slow
def test_the_first_convolution_takes_the_normalisation_shift_back(fidelity):
    # On the float model, away from the zero padding: the same BN output to float32 rounding.
    assert fidelity["shifted_first_layer_error"] < 1e-5 * max(1.0, fidelity["first_layer_scale"]), fidelity


@pytest.mark.slow
def test_the_fine_tune_keeps_the_aligned_input_range(fidelity):
    # The moving average would pull it to the batch's range (half the gray levels here).
    assert fidelity["kept_range"] == pytest.approx(sorted(fidelity["grid"]["range"]), abs=1e-7)


@pytest.mark.slow
def test_the_fine_tune_keeps_every_calibrated_range_unless_told_to_move_them(fidelity):
    assert fidelity["calibrated_range_change"] == 0, fidelity["calibrated_range_change"]
    assert fidelity["moving_range_change"] > 1e-6, fidelity["moving_range_change"]  # an average of 0.999


FORMS_CHECK = r"""
import json, os, re
os.environ["TF_USE_LEGACY_KERAS"] = "1"
import numpy as np
from ai_edge_litert.interpreter import Interpreter
from banet_tf.deploy import qat
from banet_tf.deploy.qat import rewrite
from banet_tf.deploy.qat.cli import rebuild
from banet_tf.runtime.litert import op_details
from banet_tf.models.estimator import build_banet

import keras
from banet_tf.deploy.fold import fold_output_batchnorms

def trained_like(model, rng):  # BNs of their own statistics, scales and offsets (the fold's s and o)
    for layer in model.layers + model.backbone.layers:
        if isinstance(layer, keras.layers.BatchNormalization):
            n = layer.moving_mean.shape[0]
            layer.set_weights([rng.uniform(0.5, 1.5, n) * rng.choice([-1, 1], n), rng.normal(0, 0.2, n),
                               rng.normal(0, 0.2, n), rng.uniform(0.5, 1.5, n)])
    return model

rng = np.random.default_rng(0)
# BANet-Local's folded context: its biases take the BN; the rebuild computes the folded model's function.
local = trained_like(build_banet("local", "mobilenet_v2", (64, 96), max_depth=80.0), rng)
x = rng.uniform(0, 255, (1, 64, 96, 3)).astype(np.float32)
unfolded = np.asarray(local(x, training=False))
local_folded = fold_output_batchnorms(local)["folded"]
local_gap = rewrite.max_difference(local, rewrite.to_tf_keras(local, affine=True), x)
local_fold_gap = float(np.max(np.abs(np.asarray(local(x, training=False)) - unfolded)))
try:
    rewrite.to_tf_keras(local, affine=False)
    refused = ""
except rewrite.TranslationError as error:
    refused = str(error)

# With a float-layer selection, the fusion before the float tail is still int8 (a plain one: local's).
local_rebuild = rewrite.to_tf_keras(local, affine=True)
selected = qat.quantize_model(local_rebuild, "d2s_feature_5_conv")
qat.initialise_ranges(local_rebuild, selected, [x])
selected_interpreter = Interpreter(model_content=qat.convert_qat(selected, (64, 96)))
selected_tensors = {t["index"]: t for t in selected_interpreter.get_tensor_details()}
selected_fusion = [[selected_tensors[i]["dtype"].__name__ for i in op["inputs"][:2]]
                   for op in op_details(selected_interpreter) if op["op_name"] == "CONV_2D"
                   and "/quant_attention_logits/" in selected_tensors[op["outputs"][0]]["name"]]

# As the QAT command prepares its model, with --forms of a non-default choice: the attention dense on
# 4x4 blocks, the fusion on 1x2 blocks, stage 1's convolutions on 1x4 blocks (two with a BN folded in).
model = trained_like(build_banet("markov", "mobilenet_v2", (64, 96), max_depth=80.0), rng)
dense = {"block": [4, 4], "grouped": False, "split": False}
tk_model, folded = rebuild(model, {"forward_attention": dense, "backward_attention": dense,
                                   "attention_logits": {"block": [1, 2]},
                                   **{f"d2s_{role}_1_conv": {"block": [1, 4]}
                                      for role in ("forward", "backward", "feature")}})
folded = folded["folded"]
rebuild_gap = rewrite.max_difference(model, tk_model, x)
images = [rng.uniform(0, 255, (1, 64, 96, 3)).astype(np.float32) for _ in range(2)]
qat_model = qat.quantize_model(tk_model)
qat.initialise_ranges(tk_model, qat_model, images)
interpreter = Interpreter(model_content=qat.convert_qat(qat_model, (64, 96)))
interpreter.allocate_tensors()
tensors = {t["index"]: t for t in interpreter.get_tensor_details()}
produced = {i for op in op_details(interpreter) for i in op["outputs"]}
attention = [(op["op_name"], [int(d) for d in tensors[op["inputs"][1]]["shape"]] if op["op_name"] == "CONV_2D"
               else None, bool(op["inputs"][1] not in produced) if op["op_name"] == "CONV_2D" else None)
             for op in op_details(interpreter)
             if re.search(r"/quant_(forward|backward)_attention/", tensors[op["outputs"][0]]["name"])]
on_blocks = [([int(d) for d in tensors[op["inputs"][0]]["shape"]], [int(d) for d in tensors[op["inputs"][1]]["shape"]],
              tensors[op["inputs"][1]]["dtype"].__name__, bool(op["inputs"][1] not in produced))
             for op in op_details(interpreter) if op["op_name"] == "CONV_2D"
             and re.search(r"/quant_(attention_logits|d2s_[a-z]+_1_conv)/", tensors[op["outputs"][0]]["name"])]
maps = [op["op_name"] for op in op_details(interpreter)
        if re.search(r"/quant_d2s_(forward|backward)_(maps|out_bn|add)/", tensors[op["outputs"][0]]["name"])]
context = [(op["op_name"], tensors[op["outputs"][0]]["dtype"].__name__,
            int(np.prod(tensors[op["outputs"][0]]["shape"]))) for op in op_details(interpreter)
           if re.search(r"/quant_d2s_forward_context_(pool|upsample)", tensors[op["outputs"][0]]["name"])]
all_ops = sorted({op["op_name"] for op in op_details(interpreter)})
inp = interpreter.get_input_details()[0]
interpreter.set_tensor(inp["index"], np.clip(np.round(images[0]), 0, 255).astype(np.uint8))
interpreter.invoke()
deployed = interpreter.get_tensor(interpreter.get_output_details()[0]["index"]).reshape(-1)
simulated = qat_model(images[0], training=False).numpy().reshape(-1)
print(json.dumps({"attention": attention, "on_blocks": on_blocks, "selected_fusion": selected_fusion,
                  "blocks": {n: list(tk_model.get_layer(n).block) for n in ("attention_logits", "d2s_forward_1_conv")},
                  "maps": maps, "context": context, "all_ops": all_ops,
                  "folded": folded, "rebuild_gap": rebuild_gap,
                  "local_folded": local_folded, "local_gap": local_gap, "local_fold_gap": local_fold_gap,
                  "refused": refused,
                  "layers": {n: [list(tk_model.get_layer(n).block), tk_model.get_layer(n).grouped,
                                 tk_model.get_layer(n).split] for n in ("forward_attention", "backward_attention")},
                  "median_relative_difference": float(np.median(np.abs(deployed / simulated - 1)))}))
"""


@pytest.fixture(scope="module")
def forms_and_folds():
    result = subprocess.run([sys.executable, "-c", FORMS_CHECK], capture_output=True, text=True, timeout=900,
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT})
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_the_qat_model_takes_the_head_forms_it_is_given(forms_and_folds):
    """BANet-Markov's attention as one dense convolution on 4x4 blocks (the VNNI CPUs' int8 choice), the fusion
    on 1x2 blocks and stage 1's convolutions on 1x4 blocks."""
    report = forms_and_folds
    assert report["layers"] == {"forward_attention": [[4, 4], False, False],
                                "backward_attention": [[4, 4], False, False]}
    convolutions = [op for op in report["attention"] if op[0] == "CONV_2D"]
    # One convolution per direction, 5 maps on 4x4 blocks in and out, its filter a constant.
    assert len(convolutions) == 2, report["attention"]
    assert all(shape[0] == 5 * 16 and shape[-1] == 5 * 16 and constant for _, shape, constant in convolutions)
    # The convolutions on blocks stay the tf_keras twins, int8 with constant int8 block kernels: the fusion
    # 10 -> 5 maps on 1x2 blocks (20 -> 10 channels, 64 x 48 blocks), stage 1 96 -> 4 on 1x4 (384 -> 16, 32 x 12).
    assert report["blocks"] == {"attention_logits": [1, 2], "d2s_forward_1_conv": [1, 4]}
    on_blocks = sorted((x[1:], w, dtype, constant) for x, w, dtype, constant in report["on_blocks"])
    assert on_blocks == [([32, 12, 384], [16, 1, 1, 384], "int8", True)] * 3 + [
        ([64, 48, 20], [10, 3, 3, 20], "int8", True)], report["on_blocks"]
    assert report["median_relative_difference"] < 0.01, report


@pytest.mark.slow
def test_a_float_layer_selection_leaves_the_fusion_int8_in_the_qat_model(forms_and_folds):
    # The fusion's only consumer is the float tail: int8 in post-training int8, and so in QAT, where it
    # was a float convolution of dequantized maps while the selection kept anything float.
    assert forms_and_folds["selected_fusion"] == [["int8", "int8"]]


@pytest.mark.slow
def test_the_output_bns_are_folded_into_the_qat_model_too(forms_and_folds):
    report = forms_and_folds
    assert report["folded"] == ["d2s_forward_out_bn", "d2s_backward_out_bn"]
    # ReLU(local' + context'): one ADD with the ReLU fused, where the BN was a depthwise convolution over the maps
    # (then the maps go from planes to pixels, for the dense attention form's space-to-depth).
    assert [op for op in report["maps"] if op not in ("RESHAPE", "TRANSPOSE")] == ["ADD", "ADD"], report["maps"]
    assert report["rebuild_gap"] < 80.0 * 1e-5  # the same function, negative scales included
    assert report["local_folded"] == ["d2s_forward_out_bn", "d2s_backward_out_bn"]
    assert report["local_fold_gap"] < 80.0 * 1e-5 and report["local_gap"] < 80.0 * 1e-5, report
    # The deployed QAT model computes its fake-quantized graph.
    assert report["median_relative_difference"] < 0.01, report
    assert "translates for QAT only" in report["refused"]


@pytest.mark.slow
def test_the_global_context_is_pooled_and_upsampled_by_int8_matrix_products_in_the_qat_model(forms_and_folds):
    # As in the post-training int8 model: two FULLY_CONNECTED ops each way, on the planes the stacking makes
    # and the map addition takes (no transpose of the full-resolution maps), in place of average pooling,
    # RESIZE_BILINEAR and their transposes.
    report = forms_and_folds
    assert not {"AVERAGE_POOL_2D", "RESIZE_BILINEAR"} & set(report["all_ops"])
    products = [op for op in report["context"] if op[0] == "FULLY_CONNECTED"]
    assert len(products) == 4 and all(dtype == "int8" for _, dtype, _ in products), report["context"]
    assert not [op for op in report["context"] if op[0] == "TRANSPOSE" and op[2] >= 64 * 96], report["context"]


def test_the_qat_forms_are_the_int8_head_forms_and_bad_ones_are_refused():
    from banet_tf import build_banet
    from banet_tf.deploy import forms
    from banet_tf.errors import ConfigError

    model = build_banet("full", "mobilenet_v2", (64, 96))
    chosen = {"fusion": {"kept": "1x2 blocks", "layers": ["attention_logits"]},
              "attention": {"kept": "4x4 blocks, one convolution", "layers": ["forward_attention",
                                                                           "backward_attention"]}}
    layer_forms = forms.qat_forms(chosen)
    assert layer_forms == {"attention_logits": {"block": [1, 2]},
                           **{name: {"block": [4, 4], "grouped": False, "split": False}
                              for name in ("forward_attention", "backward_attention")}}
    forms.set_layer_forms(model, layer_forms)
    assert (model.get_layer("forward_attention").block, model.get_layer("backward_attention").split) == ((4, 4), False)
    assert model.get_layer("attention_logits").block == (1, 2)
    forms.set_layer_forms(model, forms.qat_forms({"stage 1 1x1 convs": {"kept": "1x8 blocks",
                                                                        "layers": ["d2s_forward_1_conv"]}}))
    assert model.get_layer("d2s_forward_1_conv").block == (1, 8)
    with pytest.raises(ConfigError, match="'d2s_forward_5_conv', which is no layer of banet_full_\\w+ with forms"):
        forms.set_layer_forms(model, {"d2s_forward_5_conv": {"block": [1, 4]}})  # 1024 outputs: no forms
    with pytest.raises(ConfigError, match="forward_attention.block to \\(3, 3\\)"):
        forms.set_layer_forms(model, {"forward_attention": {"block": [3, 3]}})
    with pytest.raises(ConfigError, match="attention_logits.split to False"):
        forms.set_layer_forms(model, {"attention_logits": {"split": False}})
    assert forms.qat_forms({"fusion": None, "attention": None}) == {}
