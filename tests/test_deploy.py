"""Export, parity and on-device inference: a briefly trained model through SavedModel, TFLite and LiteRT."""

import json
import os
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from banet_tf.config import DataConfig, ModelConfig, TrainConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPORT = os.path.join(ROOT, "deploy", "export_tflite.py")
INFER = os.path.join(ROOT, "deploy", "infer_tflite.py")


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A BANet-Full (mobilenet_v2, 96x320) trained briefly on a KITTI-layout sample."""
    from banet_tf.data.sample import write_kitti_sample
    from banet_tf.training.trainer import Trainer

    root = tmp_path_factory.mktemp("deploy_kitti")
    write_kitti_sample(str(root), count=24, seed=5)
    out = tmp_path_factory.mktemp("deploy_runs")
    data = DataConfig(dataset="kitti", data_root=str(root), input_size=(96, 320), downsample=4, deterministic=True)
    model = ModelConfig(backbone="mobilenet_v2", input_size=(96, 320))
    train = TrainConfig(out_dir=str(out), name="run", epochs=4, steps_per_epoch=4, batch_size=4,
                        learning_rate=1e-3, val_split="val", batchnorm_momentum=0.9, plateau_patience=5)
    Trainer(data, model, train, log=lambda *a: None).run()
    return out / "run"


@pytest.fixture(scope="module")
def exported(trained_run):
    result = subprocess.run(
        [sys.executable, EXPORT, "--run", str(trained_run), "--formats", "float32", "int8", "integer",
         "--calibration-samples", "8", "--depth-scale-samples", "6", "--qat", "--qat-steps", "2",
         "--qat-batch-size", "2", "--head-forms", "timed"],
        capture_output=True, text=True, timeout=1200, cwd=ROOT)
    return trained_run / "export", result


@pytest.mark.slow
def test_the_export_prints_no_tensorflow_or_litert_notices(exported):
    # Start-up lines, the converter's settings, the XNNPACK delegate's line (once per process: the
    # input-range and parity interpreters, the QAT process's own), the Interpreter deprecation warning.
    from banet_tf import quiet

    _, result = exported
    output = result.stdout + result.stderr
    assert not [line for line in output.splitlines() if quiet.NOTICES.search(line)], output[-3000:]
    assert "tf.lite.Interpreter is deprecated" not in output


@pytest.mark.slow
def test_export_writes_builtin_static_models_and_a_parity_report(exported):
    folder, result = exported
    assert result.returncode in (0, 1), result.stderr[-3000:]
    report = json.loads((folder / "export.json").read_text())
    for fmt in ("float32", "int8"):
        info = report["files"][fmt]
        assert not info["flex_ops"] and not info["dynamic_tensors"]
        assert info["input"]["shape"] == [1, 96, 320, 3] and info["output"]["dtype"] == "float32"
    assert report["files"]["int8"]["input"]["dtype"] == "uint8"
    # The output BNs of the two attention roles were folded before the SavedModel (banet_tf.deploy.fold).
    assert report["output_batchnorms"] == {"folded": ["d2s_forward_out_bn", "d2s_backward_out_bn"], "kept": {}}
    # Each file describes itself (banet_tf.runtime.metadata), read back without TensorFlow's help.
    from banet_tf.data.sample import KITTI_FX
    from banet_tf.runtime import metadata

    camera = json.loads((folder.parent / "camera.json").read_text())
    assert camera["focal_px"] == pytest.approx(KITTI_FX / 4)  # the run half-samples by 4
    int8_groups = [s for s in report["files"]["int8"]["float_selection"] if s["kept"]][-1]["float_groups"]
    for fmt in ("float32", "int8", "qat_int8"):
        description = metadata.read_file(str(folder / f"banet_{fmt}.tflite"))
        assert description["format"] == fmt and description["variant"] == "full"
        assert description["backbone"] == "mobilenet_v2" and description["input"]["size"] == [96, 320]
        scale = {} if fmt == "float32" else {"depth_scale": report["files"][fmt]["depth_scale"]["factor"]}
        assert description["output"] == {"units": "m", "max_depth": 80.0, "dtype": "float32", **scale}
        assert description["training"]["dataset"] == "kitti" and description["training"]["split"] == "train"
        assert description["training"]["focal_px"] == pytest.approx(KITTI_FX / 4)
        expected_input = ("uint8", 1.0, 0) if fmt != "float32" else ("float32", 0.0, 0)
        assert (description["input"]["dtype"], description["input"]["scale"],
                description["input"]["zero_point"]) == expected_input
    assert metadata.read_file(str(folder / "banet_int8.tflite"))["float_layers"]["selected"] == int8_groups
    # The head's forms, timed here in each precision: the faster of each kept, the timings recorded, and
    # each file computed in its precision's forms (the attention as one convolution per direction, or two).
    from ai_edge_litert.interpreter import Interpreter

    from banet_tf.deploy.forms import ATTENTION_FORMS, FUSION_FORMS, gpu_runs
    from banet_tf.runtime.litert import op_details

    attention = {"2x4 blocks", "4x4 blocks", "2x4 blocks, one convolution", "4x4 blocks, one convolution"}
    for fmt in ("float32", "int8"):
        assert report["forms"][fmt]["formats"] == [fmt]
        chosen = report["forms"][fmt]["chosen"]
        for what, forms in (("fusion", {"1x4 blocks", "1x2 blocks", "plain"}), ("attention", attention)):
            timed = chosen[what][f"{fmt}_ms"]
            assert set(timed) == forms
            # float32's files are a GPU's: the fastest of the forms a GPU delegate runs whole, at a cost recorded.
            options = FUSION_FORMS if what == "fusion" else ATTENTION_FORMS
            allowed = [name for name in timed if fmt == "int8" or gpu_runs(options[name])]
            assert chosen[what]["kept"] == min(allowed, key=timed.get)
            if fmt == "float32":
                assert chosen[what]["gpu"]["fastest"] == min(timed, key=timed.get)
        interpreter = Interpreter(model_path=str(folder / f"banet_{fmt}.tflite"))
        names = {t["index"]: t["name"] for t in interpreter.get_tensor_details()}
        convolutions = [op for op in op_details(interpreter) if op["op_name"] == "CONV_2D"
                        and "/forward_attention" in names[op["outputs"][0]]]
        assert len(convolutions) == (2 if ATTENTION_FORMS[chosen["attention"]["kept"]]["split"] else 1), fmt
    # The float tail: the int8 model's depth is not cut to the 256 levels of an int8 tensor.
    from banet_tf.data.middlebury import load_motorcycle
    from banet_tf.runtime.imaging import fit_to_input
    from banet_tf.runtime.litert import DepthModel, op_details

    network_input, _ = fit_to_input(load_motorcycle()[0], (96, 320))
    int8 = DepthModel(str(folder / "banet_int8.tflite"))
    assert len(np.unique(int8.predict(network_input))) > 256
    # The input is the camera frame as it is, whatever range the calibration images spanned.
    assert int8.input_scale == 1.0 and int8.input_zero_point == 0
    # Eq. 2's softmax is in the float tail too; every convolution, the 3x3 one before it included, is int8,
    # but for the 1x1 convolutions that the float-layer selection kept float (named in export.json).
    from banet_tf.deploy.int8 import FLOAT_CANDIDATES, selected

    selection = report["files"]["int8"]["float_selection"]
    kept = dict(FLOAT_CANDIDATES)
    patterns = [kept[name] for name in selected(selection)["float_groups"]]
    tensors = {t["index"]: t for t in int8.interpreter.get_tensor_details()}
    dtypes: dict[str, set] = {}
    float_weights = 0
    for op in op_details(int8.interpreter):
        output = tensors[op["outputs"][0]]
        dtype = np.dtype(output["dtype"]).name
        if op["op_name"] in ("CONV_2D", "DEPTHWISE_CONV_2D") and dtype == "float32":
            assert any(re.search(f"/(?:{p})_", output["name"]) for p in patterns), output["name"]
            # A dynamic-range convolution: float output, int8 kernel.
            assert op["op_name"] == "CONV_2D" and tensors[op["inputs"][1]]["dtype"] == np.int8, output["name"]
            float_weights += int(np.prod(tensors[op["inputs"][1]]["shape"]))
            continue
        dtypes.setdefault(op["op_name"], set()).add(dtype)
    # The softmax runs on planes (`softmax_over_maps`): its EXP and DIV, and Eq. 3's SUM.
    assert "SOFTMAX" not in dtypes
    assert dtypes["EXP"] == dtypes["DIV"] == dtypes["SUM"] == dtypes["LOGISTIC"] == {"float32"}, dtypes
    assert dtypes["CONV_2D"] == dtypes["DEPTHWISE_CONV_2D"] == {"int8"}, dtypes
    assert (folder / "banet_int8.tflite").stat().st_size <= \
        0.30 * (folder / "banet_float32.tflite").stat().st_size + float_weights
    # Each step of the selection is measured, and it stops at the target or when nothing is left to try.
    from banet_tf.deploy.int8 import INT8_TARGET, MIN_GAIN

    assert selection[0]["tried"] is None and selection[0]["float_groups"] == []
    assert all(0 <= step["median_relative_difference"] < 1 for step in selection)
    best = selection[0]
    for step in selection[1:]:  # each group is tried once the best so far is above the target, kept if it helps
        assert best["median_relative_difference"] > INT8_TARGET
        gain = step["median_relative_difference"] < (1 - MIN_GAIN) * best["median_relative_difference"]
        assert step["kept"] == gain
        assert step["tried"] == " + ".join(step["groups"]) and step["groups"][-1] not in best["float_groups"]
        assert step["float_groups"] == best["float_groups"] + step["groups"] * step["kept"]
        best = step if step["kept"] else best
    assert (folder / "saved_model" / "saved_model.pb").is_file()
    parity = json.loads((folder / "parity.json").read_text())
    builtin = {f"{fmt} (builtin kernels)" for fmt in ("int8", "integer", "qat_int8")}
    assert set(parity["rows"]) == {"keras", "float32", "int8", "integer", "qat_int8", *builtin}
    assert parity["rows"]["int8"]["latency_ms"] > 0 and "| int8 |" in (folder / "parity.md").read_text()
    # Measured against the float32 depth: zero for float32 itself, and not for int8.
    assert parity["rows"]["float32"]["middlebury_vs_float32"] == 0
    assert 0 < parity["rows"]["int8"]["middlebury_vs_float32"] < 100
    assert parity["rows"]["float32"]["split_vs_float32"] == 0
    assert all(0 < parity["rows"][fmt]["split_vs_float32"] < 100 for fmt in ("int8", "qat_int8"))
    # The per-layer errors of the QuantizationDebugger: ranked, finite, named after the model's layers.
    errors = parity["int8_float_layers"]["layer_errors"]
    assert len(errors) == 10 and all(np.isfinite(e["rmse_over_std"]) and e["rmse_over_scale"] > 0 for e in errors)
    assert [e["rmse_over_std"] for e in errors] == sorted((e["rmse_over_std"] for e in errors), reverse=True)
    assert all(e["tensor"].startswith("banet_full_mobilenet_v2") for e in errors)
    assert "Largest per-layer errors" in (folder / "parity.md").read_text()
    # The exit status is the threshold check.
    assert (result.returncode == 1) == bool(parity["breaches"])


@pytest.mark.slow
def test_the_integer_only_file_has_no_float_op_and_scores_like_float(exported):
    """banet_integer.tflite: uint8 in, int8 and int16 ops only, an int16 output over [0, max depth]; the
    selection's steps are in export.json, and the parity report scores it under both kernels."""
    from ai_edge_litert.interpreter import Interpreter

    from banet_tf.deploy.integer import INT16_MAX, TARGET, census, exceptions
    from banet_tf.runtime import metadata
    from banet_tf.runtime.litert import op_details

    folder, result = exported
    content = (folder / "banet_integer.tflite").read_bytes()
    report = json.loads((folder / "export.json").read_text())["files"]["integer"]
    assert report["census"] == census(content) and exceptions(content) == report["exceptions"] == []
    assert {key.split()[1] for key in report["census"]} <= {"int8", "int16"}, report["census"]
    assert not {"DEPTH_TO_SPACE", "SPACE_TO_DEPTH", "EXP", "REDUCE_MAX", "DEQUANTIZE"} & \
        {key.split()[0] for key in report["census"]}
    assert report["census"]["LOGISTIC int16"] == 1 and report["census"]["CAST int16"] == 1
    interpreter = Interpreter(model_content=content)
    tensors = {t["index"]: t for t in interpreter.get_tensor_details()}
    for op in op_details(interpreter):  # every tensor between the input and the output is an integer
        for index in (*op["inputs"], *op["outputs"]):
            if index >= 0:
                assert np.dtype(tensors[index]["dtype"]).kind in "iu", (op["op_name"], tensors[index]["name"])
    (model_input,), (output,) = interpreter.get_input_details(), interpreter.get_output_details()
    assert model_input["dtype"] == np.uint8 and model_input["quantization"] == (1.0, 0)
    assert output["dtype"] == np.int16 and output["quantization"][0] == pytest.approx(80.0 / INT16_MAX)
    # w8a16 first, then each group tried in int8, kept within the target (or no worse than before) under
    # both kernels; Eq. 2's fusion and softmax stay int16.
    assert "SOFTMAX int16" in report["census"]
    steps = report["selection"]
    assert steps[0]["tried"] is None and len(steps) > 5
    error = steps[0]["median_relative_difference"]
    for step in steps[1:]:
        assert step["kept"] == (step["median_relative_difference"] <= max(TARGET, error))
        error = step["median_relative_difference"] if step["kept"] else error
    assert report["int8_groups"] == [step["tried"] for step in steps[1:] if step["kept"]]
    assert "backbone" in report["int8_groups"]
    description = metadata.read_file(str(folder / "banet_integer.tflite"))
    assert description["format"] == "integer"
    assert description["float_layers"]["int8_activations"] == report["int8_groups"]
    # Scored like the others: close to float32, under XNNPACK and under the builtin kernels.
    parity = json.loads((folder / "parity.json").read_text())
    for label in ("integer", "integer (builtin kernels)"):
        assert 0 < parity["rows"][label]["middlebury_vs_float32"] < 2, label
        assert parity["rows"][label]["kernels"] == ("builtin" if "builtin" in label else "xnnpack")
    # The gate holds on XNNPACK's rows; the builtin kernels' breaches are their own list, from their rows.
    from banet_tf.deploy.parity import BUILTIN, breaches

    builtin_rows = {label: row for label, row in parity["rows"].items() if row.get("kernels") == "builtin"}
    assert set(builtin_rows) == {label for label in parity["rows"] if label.endswith(BUILTIN)}
    assert parity["builtin_breaches"] == breaches(builtin_rows, parity["limits"], parity["gated"])
    assert not any(BUILTIN in line for line in parity["breaches"])
    assert "With LiteRT's builtin kernels (no XNNPACK)" in (folder / "parity.md").read_text()
    assert "banet_integer.tflite" in result.stdout and "no float op" in result.stdout


@pytest.mark.slow
def test_qat_int8_is_fine_tuned_in_its_own_process_and_exported_like_int8(exported):
    folder, result = exported
    assert result.returncode in (0, 1), result.stderr[-3000:]
    info = json.loads((folder / "export.json").read_text())["files"]["qat_int8"]
    assert not info["flex_ops"] and not info["dynamic_tensors"]
    assert info["input"] == {"shape": [1, 96, 320, 3], "dtype": "uint8", "scale": 1.0, "zero_point": 0}
    assert info["output"]["dtype"] == "float32"
    # Integer throughout but the float tail: no float island, i.e. nothing dequantized is quantized again
    # (the QUANTIZE ops take the uint8 input or requantize int8); what is dequantized feeds the tail only
    # (the logits, or ops of Eq. 2 that LiteRT can run in int8, such as the max over the maps; the features).
    assert info["ops"]["CONV_2D"] >= 50
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    from banet_tf.runtime.litert import op_details

    qat_model = Interpreter(model_path=str(folder / "banet_qat_int8.tflite"),
                            experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    tensors = {t["index"]: t for t in qat_model.get_tensor_details()}
    qat = json.loads((folder / "qat.json").read_text())
    # Float islands are allowed in what the int8 export's float-layer selection kept float, which QAT mirrors.
    kept = qat["float_layers"]
    float_island = re.compile(rf"/quant_(?:{kept})/") if kept else None
    for op in op_details(qat_model):
        source = tensors[op["inputs"][0]]
        if op["op_name"] == "QUANTIZE" and source["dtype"] == np.float32:
            assert float_island and float_island.search(source["name"]), source["name"]
        if op["op_name"] == "DEQUANTIZE":
            assert re.search(r"/quant_(attention|depth_logits|features)/", source["name"]) or (
                float_island and float_island.search(source["name"])), source["name"]
    float32 = json.loads((folder / "export.json").read_text())["files"]["float32"]
    assert info["size_bytes"] <= 0.3 * float32["size_bytes"]
    # The head forms that the int8 export kept, in the QAT model too: the attention's (one or two
    # convolutions), the fusion's and the finest stage convolutions' blocks.
    from banet_tf.deploy.forms import qat_forms

    chosen = json.loads((folder / "export.json").read_text())["forms"]["int8"]["chosen"]
    assert qat["forms"] == qat_forms(chosen)
    assert {"forward_attention", "backward_attention", "attention_logits", "d2s_forward_1_conv"} <= set(qat["forms"])
    assert qat["output_batchnorms"] == {"folded": ["d2s_forward_out_bn", "d2s_backward_out_bn"], "kept": {}}
    convolutions = [op for op in op_details(qat_model) if op["op_name"] == "CONV_2D"
                    and "/quant_forward_attention/" in tensors[op["outputs"][0]]["name"]]
    assert len(convolutions) == (2 if qat["forms"]["forward_attention"]["split"] else 1)
    assert qat["steps"] == 2 and len(qat["losses"]) == 2 and all(np.isfinite(qat["losses"]))
    # The fine-tune moved what it trains: every kernel, bias and BN scale and offset.
    assert qat["ranges"] == "calibrated"
    changed = qat["weights_changed"]
    assert changed["changed"] > 0.9 * changed["trainable_variables"] and 0 < changed["max_abs_change"] < 1.0, \
        changed
    assert qat["ranges_initialised"] > 20
    # The fine-tune stays only if it brought the model closer to the float model on held-out images.
    difference = qat["difference_from_float"]
    assert 0 < difference["before"] < 0.5 and 0 < difference["after"] < 0.5
    assert qat["fine_tune_kept"] == (difference["after"] <= difference["before"])
    # Distillation by default: the loss is the relative difference from the float model, which starts small.
    assert qat["target"] == "float" and 0 <= qat["losses"][0] < 0.5
    # The tf_keras rebuild computes the Keras 3 model's function (float32 rounding apart).
    assert qat["keras3_tf_keras_max_diff_m"] < 80.0 * 1e-5
    # Fine-tuning moves this briefly trained model, in either direction (the report gates |delta|);
    # what must hold is that the QAT model is no worse than float beyond the thresholds.
    row = json.loads((folder / "parity.json").read_text())["rows"]["qat_int8"]
    split = next(name for name in row["delta"] if name != "middlebury")
    delta = row["delta"][split]
    assert delta["absrel"] <= 1.0 and delta["d25"] >= -1.0 and delta["silog"] <= 1.0, delta


@pytest.mark.slow
def test_the_quantized_files_carry_their_depth_scale_correction(exported):
    # Fitted against the float32 depth on training images' ground-truth pixels, and folded into each file's
    # scaling to metres: its mean log error there is then zero (banet_tf.deploy.depth_scale).
    from banet_tf.deploy import depth_scale

    folder, _ = exported
    files = json.loads((folder / "export.json").read_text())["files"]
    parity = json.loads((folder / "parity.json").read_text())
    for fmt in ("int8", "qat_int8"):
        scale = files[fmt]["depth_scale"]
        assert scale["images"] == 6 and 0 < scale["pixels"] < 6 * 96 * 320, scale  # --depth-scale-samples
        error = scale["mean_log_error"]
        assert abs(error["after"]) < 1e-4 and abs(error["after"]) < abs(error["before"]), scale
        assert scale["factor"] == pytest.approx(np.exp(-error["before"]), rel=1e-9)
        stored = depth_scale.scale_of((folder / f"banet_{fmt}.tflite").read_bytes())
        assert stored == pytest.approx(80.0 * scale["factor"], rel=1e-6), (fmt, stored)
        assert parity["depth_scale"][fmt] == scale
        assert f"{fmt}: depth scale x{scale['factor']:.5f}" in (folder / "parity.md").read_text()
    assert depth_scale.scale_of((folder / "banet_float32.tflite").read_bytes()) == 80.0


def _normalised_image(content: bytes, levels: np.ndarray) -> np.ndarray:
    """The int8 model's normalised image (the map its first CONV_2D reads), dequantized, for a uint8 input."""
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    from banet_tf.runtime.litert import op_details

    interpreter = Interpreter(model_content=content, experimental_preserve_all_tensors=True,
                              experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    interpreter.allocate_tensors()
    interpreter.set_tensor(interpreter.get_input_details()[0]["index"], levels)
    interpreter.invoke()
    first = next(op for op in op_details(interpreter) if op["op_name"] == "CONV_2D")
    tensor = next(t for t in interpreter.get_tensor_details() if t["index"] == first["inputs"][0])
    scale, zero_point = tensor["quantization"]
    return (interpreter.get_tensor(tensor["index"]).astype(np.float64) - zero_point) * scale


@pytest.mark.slow
def test_every_gray_level_reaches_the_int8_backbone_exactly(exported):
    # mobilenet_v2's x / 127.5 - 1 on [-1, 1] has every gray level on a rounding tie of its 2/255 grid, and
    # calibration had widened x / 127.5 to a grid of 1.5 levels; shifted by half a step (taken back in
    # Conv1's bias), the normalised image is exact for all 256 levels (banet_tf.deploy.input_grid).
    folder, _ = exported
    grid = json.loads((folder / "export.json").read_text())["files"]["int8"]["input_grid"]
    assert grid["compensated_in"] == "Conv1" and grid["step"] == pytest.approx(2 / 255, rel=1e-5), grid
    assert [abs(v) for v in grid["shift"]] == pytest.approx([1 / 255] * 3, rel=1e-4)
    levels = (np.arange(96 * 320 * 3) % 256).reshape(1, 96, 320, 3).astype(np.uint8)
    normalised = _normalised_image((folder / "banet_int8.tflite").read_bytes(), levels)
    assert np.max(np.abs(normalised - (levels / 127.5 - 1 + np.asarray(grid["shift"])))) < 1e-6


def test_the_map_convolutions_before_a_float_stack_are_each_on_their_own_range(exported):
    # The quantizer gives every input of a concatenation one scale, through depth-to-space and reshapes,
    # even where the concatenation stays float; the export puts each back on its own calibrated range
    # (banet_tf.deploy.output_ranges), and records it.
    from banet_tf.deploy.int8 import selected
    from banet_tf.runtime.litert import interpreter_of, op_details

    folder, _ = exported
    info = json.loads((folder / "export.json").read_text())["files"]["int8"]
    interpreter = interpreter_of(model_path=str(folder / "banet_int8.tflite"))
    tensors = {t["index"]: t for t in interpreter.get_tensor_details()}
    scales = {t["name"]: t["quantization"][0] for t in tensors.values()}
    for row in info["own_ranges"]:
        assert row["own_scale"] < row["scale"] and scales[row["tensor"]] == pytest.approx(row["own_scale"])
    # The stage convolutions' int8 outputs, per role of the head: one scale per stage.
    stages: dict[str, dict[str, float]] = {}
    for op in op_details(interpreter):
        output = tensors[op["outputs"][0]]
        match = re.search(r"/d2s_(\w+)_(\d)_conv_1/Conv2D", output["name"])
        if op["op_name"] == "CONV_2D" and match and output["dtype"] == np.int8:
            stages.setdefault(match.group(1), {})[match.group(2)] = output["quantization"][0]
    assert stages, "no int8 stage convolution found"
    if "D2S map stacks" in selected(info["float_selection"])["float_groups"]:
        assert info["own_ranges"], info["own_ranges"]
        for role, per_stage in stages.items():
            assert len(set(per_stage.values())) == len(per_stage), (role, per_stage)
    else:  # an int8 stack takes its inputs on one scale
        assert info["own_ranges"] == []
        for role, per_stage in stages.items():
            assert len(set(per_stage.values())) == 1, (role, per_stage)


@pytest.mark.slow
def test_int8_and_float32_parity_within_thresholds(exported):
    folder, _ = exported
    parity = json.loads((folder / "parity.json").read_text())
    rows = parity["rows"]
    for data_name, delta in rows["int8"]["delta"].items():
        assert abs(delta["absrel"]) <= 1.0, (data_name, delta)
        assert abs(delta["d25"]) <= 1.0, (data_name, delta)
        assert delta["silog"] <= 1.0, (data_name, delta)
    assert any("middlebury" in name for name in rows["int8"]["metrics"])
    for data_name, delta in rows["float32"]["delta"].items():
        assert max(abs(v) for v in delta.values()) < 0.01, (data_name, delta)
    assert (folder / "banet_int8.tflite").stat().st_size <= 0.30 * (folder / "banet_float32.tflite").stat().st_size


@pytest.mark.slow
def test_float32_tflite_matches_keras(exported, trained_run):
    from banet_tf.data.middlebury import load_motorcycle
    from banet_tf.models.estimator import load_model
    from banet_tf.runtime.imaging import fit_to_input
    from banet_tf.runtime.litert import DepthModel

    folder, _ = exported
    network_input, _ = fit_to_input(load_motorcycle()[0], (96, 320))
    expected = np.asarray(load_model(str(trained_run / "best.keras"))(network_input[None]))[0, ..., 0]
    got = DepthModel(str(folder / "banet_float32.tflite")).predict(network_input)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_float16_and_dynamic_range_tflite_load_run_and_agree_with_float32(exported):
    """The two formats the default export writes beside float32 and int8, from the same SavedModel."""
    from banet_tf.data.middlebury import load_motorcycle
    from banet_tf.deploy.export import convert, inspect_tflite
    from banet_tf.runtime.imaging import fit_to_input
    from banet_tf.runtime.litert import DepthModel

    folder, _ = exported
    network_input, _ = fit_to_input(load_motorcycle()[0], (96, 320))
    reference = DepthModel(str(folder / "banet_float32.tflite")).predict(network_input)
    for fmt, tolerance in (("float16", 0.01), ("dynamic", 0.05)):
        content = convert(str(folder / "saved_model"), fmt)
        path = folder.parent / f"check_{fmt}.tflite"
        path.write_bytes(content)
        model = DepthModel(str(path))
        assert model.input_dtype == np.float32 and model.input_size == (96, 320)
        depth = model.predict(network_input)
        relative = np.abs(depth - reference) / reference
        assert np.median(relative) < tolerance, (fmt, float(np.median(relative)))
        assert not np.array_equal(depth, reference), fmt  # it is another model, not float32 again
        ops = inspect_tflite(content)["ops"]
        if fmt == "float16":  # float16 weights, dequantized once at load
            assert ops.get("DEQUANTIZE", 0) > 0, ops
        assert len(content) < 0.6 * (folder / "banet_float32.tflite").stat().st_size, fmt


def test_flex_ops_and_dynamic_shapes_are_refused():
    import tensorflow as tf

    from banet_tf.deploy.export import ExportError, check_deployable

    def converted(function, signature, flex=False):
        concrete = tf.function(function, input_signature=signature).get_concrete_function()
        converter = tf.lite.TFLiteConverter.from_concrete_functions([concrete])
        converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS] + (
            [tf.lite.OpsSet.SELECT_TF_OPS] if flex else [])
        return converter.convert()

    static = converted(lambda x: tf.nn.relu(x) * 2.0, [tf.TensorSpec((1, 4, 4, 3), tf.float32)])
    assert check_deployable(static, "float32") is static
    dynamic = converted(lambda x: tf.nn.relu(x) * 2.0, [tf.TensorSpec((None, None, None, 3), tf.float32)])
    with pytest.raises(ExportError, match="the float32 model has dynamic dimensions in"):
        check_deployable(dynamic, "float32")
    flex = converted(lambda x: tf.linalg.inv(x), [tf.TensorSpec((1, 3, 3), tf.float32)], flex=True)
    with pytest.raises(ExportError, match=r"the int8 model needs Flex \(select TF\) ops \['FlexMatrixInverse'\]"):
        check_deployable(flex, "int8")


_NO_TF_DRIVER = """
import runpy, sys
sys.argv = [{script!r}, *sys.argv[1:]]
try:
    runpy.run_path({script!r}, run_name="__main__")
    code = 0
except SystemExit as exit:
    code = exit.code
print("EXIT", code)
print("TENSORFLOW_IMPORTED", any(m == "tensorflow" or m.startswith("tensorflow.") for m in sys.modules))
"""


def _infer(*args, script=INFER):
    """Runs a device-side script in a fresh interpreter: its exit code, and whether TensorFlow got imported."""
    driver = _NO_TF_DRIVER.format(script=script)
    result = subprocess.run([sys.executable, "-c", driver, *map(str, args)], capture_output=True, text=True,
                            timeout=300, cwd=ROOT)
    lines = dict(line.split(" ", 1) for line in result.stdout.splitlines() if line.startswith(("EXIT", "TENSOR")))
    return result, int(lines.get("EXIT", "-1")), lines.get("TENSORFLOW_IMPORTED")


@pytest.mark.slow
def test_infer_on_the_real_photo_without_tensorflow(exported, tmp_path):
    from banet_tf.data.middlebury import load_motorcycle

    folder, _ = exported
    rgb = load_motorcycle()[0]
    photo = tmp_path / "motorcycle.png"
    cv2.imwrite(str(photo), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    result, code, tf_imported = _infer(folder / "banet_int8.tflite", photo, "--out", tmp_path / "out",
                                       "--benchmark", "3")
    assert code == 0, result.stdout + result.stderr
    assert tf_imported == "False"
    assert "median" in result.stdout and "p90" in result.stdout
    assert "model: BANet-full (mobilenet_v2), int8, 96x320 input, depth in m up to 80.0" in result.stdout
    assert "camera: the training camera is assumed" in result.stdout
    png = cv2.imread(str(tmp_path / "out" / "motorcycle_depth.png"), cv2.IMREAD_UNCHANGED)
    depth = np.load(tmp_path / "out" / "motorcycle_depth.npy")
    assert png.dtype == np.uint16 and png.shape == depth.shape == rgb.shape[:2]
    # What the CLI wrote is the runtime's own prediction of the photo, at the photo's size.
    from banet_tf.runtime.infer import predict_image
    from banet_tf.runtime.litert import DepthModel

    expected = predict_image(DepthModel(str(folder / "banet_int8.tflite")), rgb)
    np.testing.assert_array_equal(depth, expected)
    np.testing.assert_array_equal(png, np.round(expected.astype(np.float64) * 256.0).astype(np.uint16))
    color = cv2.imread(str(tmp_path / "out" / "motorcycle_depth_color.png"))
    assert color.shape[0] == rgb.shape[0] and color.shape[1] > rgb.shape[1]  # the legend on the right
    # Another camera: the same prediction, rescaled by the focal lengths and the fitting to the input.
    from banet_tf.runtime.imaging import fit_to_input, focal_scale
    from banet_tf.runtime.metadata import read_file

    result, code, tf_imported = _infer(folder / "banet_int8.tflite", photo, "--out", tmp_path / "focal",
                                       "--focal-px", "2000")
    assert code == 0 and tf_imported == "False", result.stdout + result.stderr
    assert "camera: fx 2000.0 px; depth rescaled" in result.stdout
    trained = read_file(str(folder / "banet_int8.tflite"))["training"]["focal_px"]
    factor = focal_scale(2000.0, fit_to_input(rgb, (96, 320))[1], trained)
    assert abs(factor - 1) > 0.1
    np.testing.assert_allclose(np.load(tmp_path / "focal" / "motorcycle_depth.npy"), depth * factor, rtol=1e-5)


# Emulated Arm CPUs (qemu): each model's features, from the kernel's hwcaps (AT_HWCAP 16, AT_HWCAP2 26).
ARM_CPUS = {"cortex-a72": "NEON", "neoverse-n1": "dotprod", "max,sme=off": "i8mm"}
ARM_FEATURES = ("import ctypes; getauxval = ctypes.CDLL(None).getauxval; getauxval.restype = ctypes.c_ulong; "
                "hw, hw2 = getauxval(16), getauxval(26); "
                "print(' '.join(name for name, bit in (('NEON', hw & 2), ('dotprod', hw & 1 << 20), "
                "('i8mm', hw2 & 1 << 13)) if bit))")


# `python SCRIPT ARGS...` for each command of a JSON list, in one process: the script runs as its command line
# runs it (`__main__`, its own argv), and the exit statuses are printed at the end.
ARM_SCRIPT_RUNS = ("import json, runpy, sys\ncodes = []\nfor argv in json.loads(sys.argv[1]):\n"
                   "    sys.argv = argv\n    try:\n        runpy.run_path(argv[0], run_name='__main__')\n"
                   "    except SystemExit as done:\n        codes.append(done.code)\n"
                   "print('exit statuses', codes, flush=True)\n")


def _ulps(a, b):
    """The largest distance between `a` and `b` (positive float32) in units in the last place."""
    return int(np.abs(a.view(np.int32).astype(np.int64) - b.view(np.int32)).max())


@pytest.mark.slow
def test_infer_on_emulated_arm_cpus_gives_the_x86_depth(exported, tmp_path):
    """deploy/infer_tflite.py as it is, on LiteRT's aarch64 wheel under qemu, with XNNPACK's NEON, dotprod
    and i8mm kernels: the float32, int8 and integer-only files give x86's depth, to the float kernels' last
    bits.

    The three Arm models agree bit for bit: the integer kernels are exact whatever their instructions.
    Against x86 (AVX2 or AVX-512) the float ops' kernels differ in their order of fused multiply-adds and
    their polynomial for the sigmoid, which leaves a few units in the last place (6 measured, 16 allowed) at
    the model's output, for the float32 file and the int8 file's float tail alike. Mapped back to a photo's
    own size, OpenCV's float bilinear resize, whose SIMD paths differ the same way, adds its own (32 ulps
    measured, 2e-5 relative allowed). The integer-only file's int16 ops run LiteRT's builtin kernels, whose
    NEON and x86 paths round a few ties apart: 0.17 % of the pixels measured one int8 step of a layer off,
    which is 30 output steps (0.27 % of their depth; 1 % of the pixels and 1 % of the depth allowed).
    """
    from conftest import require_arm64

    from banet_tf.data.middlebury import load_motorcycle

    sysroot = require_arm64()
    folder, _ = exported
    rgb = cv2.cvtColor(load_motorcycle()[0], cv2.COLOR_RGB2BGR)
    images = {"photo": rgb, "fitted": cv2.resize(rgb, (320, 96), interpolation=cv2.INTER_AREA)}
    for name, image in images.items():
        cv2.imwrite(str(tmp_path / f"{name}.png"), image)
    inputs = [str(tmp_path / f"{name}.png") for name in images]
    env = {**os.environ, "PYTHONPATH": f"{ROOT}:{sysroot}/site"}

    def qemu(cpu, *argv):
        root = os.path.join(sysroot, "cpus", cpu.split(",")[0])
        return subprocess.Popen(["qemu-aarch64-static", "-cpu", cpu, "-L", root, f"{sysroot}/usr/bin/python3.11",
                                 *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                cwd=ROOT)

    features = {cpu: qemu(cpu, "-c", ARM_FEATURES) for cpu in ARM_CPUS}
    for cpu, feature in ARM_CPUS.items():
        assert feature in features[cpu].communicate(timeout=120)[0].split(), cpu
    formats = ("float32", "int8", "integer")
    commands = [[INFER, str(folder / f"banet_{fmt}.tflite"), *inputs, "--out", str(tmp_path / "{cpu}" / fmt)]
                for fmt in formats]
    for command in commands:
        host = subprocess.run([sys.executable, *command[:-1], command[-1].format(cpu="x86")],
                              capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert host.returncode == 0, host.stdout + host.stderr
    # One emulated process per CPU runs the script on the three files in turn, as its command line would
    # (an emulated Python takes about 9 s to start and import).
    runs = {cpu: qemu(cpu, "-c", ARM_SCRIPT_RUNS, json.dumps([[*c[:-1], c[-1].format(cpu=cpu)] for c in commands]))
            for cpu in ARM_CPUS}
    for cpu, process in runs.items():
        output = process.communicate(timeout=600)[0]
        assert process.returncode == 0 and "exit statuses [0, 0, 0]" in output, f"{cpu}: {output}"
        assert output.count("runs on the LiteRT interpreter on the CPU (XNNPACK)") == 3, output
    for fmt in formats:
        for name in images:
            x86 = np.load(tmp_path / "x86" / fmt / f"{name}_depth.npy")
            arm = [np.load(tmp_path / cpu / fmt / f"{name}_depth.npy") for cpu in ARM_CPUS]
            for cpu, depth in zip(ARM_CPUS, arm, strict=True):
                np.testing.assert_array_equal(depth, arm[0], err_msg=f"{fmt} {name}: {cpu} against cortex-a72")
            if fmt == "integer":  # a few pixels a whole int8 step of some layer apart (see above)
                relative = np.abs(arm[0] - x86) / x86
                assert relative.max() <= 0.01, (name, relative.max())
                if name == "fitted":
                    assert np.mean(relative > 0) <= 0.01, np.mean(relative > 0)
                else:  # OpenCV's resize back spreads them, and adds its last bits everywhere
                    assert np.median(relative) <= 1e-5, np.median(relative)
            elif name == "fitted":
                assert _ulps(arm[0], x86) <= 16, (fmt, _ulps(arm[0], x86))
            else:
                np.testing.assert_allclose(arm[0], x86, rtol=2e-5, atol=0, err_msg=f"{fmt} {name}")


@pytest.mark.slow
def test_infer_folders_and_videos(exported, tmp_path):
    folder, _ = exported
    frames = [np.full((60, 200, 3), 40 * i, np.uint8) for i in range(1, 4)]
    images = tmp_path / "images"
    images.mkdir()
    for i, frame in enumerate(frames):
        cv2.imwrite(str(images / f"f{i}.png"), frame)
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5, (200, 60))
    for frame in frames:
        writer.write(frame)
    writer.release()
    result, code, _ = _infer(folder / "banet_float32.tflite", images, video, "--out", tmp_path / "out",
                             "--max-depth", "40")
    assert code == 0, result.stdout + result.stderr
    assert sorted(p for p in os.listdir(tmp_path / "out") if p.endswith("_depth.png")) == [
        "f0_depth.png", "f1_depth.png", "f2_depth.png"]
    from banet_tf.runtime.imaging import colorize_depth
    from banet_tf.runtime.infer import predict_image
    from banet_tf.runtime.litert import DepthModel

    model = DepthModel(str(folder / "banet_float32.tflite"))
    for i, frame in enumerate(frames):
        expected = predict_image(model, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        np.testing.assert_array_equal(np.load(tmp_path / "out" / f"f{i}_depth.npy"), expected)
    # The video: each frame the colour map of that frame's depth on the fixed scale (mp4 is lossy).
    capture = cv2.VideoCapture(str(tmp_path / "out" / "clip_depth.mp4"))
    decoded = []
    while True:
        ok, picture = capture.read()
        if not ok:
            break
        decoded.append(picture.astype(np.float32))
    assert len(decoded) == 3
    source = cv2.VideoCapture(str(video))
    for picture in decoded:  # this briefly trained model's depth hardly varies between frames: their order
        ok, frame = source.read()  # is checked with a model that follows its input (test_metadata.py)
        expected = colorize_depth(predict_image(model, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)), 40.0)
        assert ok and picture.shape == expected.shape and np.abs(picture - expected).mean() < 12.0


@pytest.mark.slow
def test_infer_bad_inputs_fail_naming_the_file(exported, tmp_path):
    folder, _ = exported
    model = folder / "banet_float32.tflite"
    corrupt = tmp_path / "corrupt.tflite"
    corrupt.write_bytes(b"not a flatbuffer" * 10)
    garbage = tmp_path / "broken.png"
    garbage.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 20)
    empty = tmp_path / "empty"
    empty.mkdir()
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((20, 30, 3), np.uint8))
    cases = [
        ((tmp_path / "missing.tflite", good), "missing.tflite"),
        ((corrupt, good), "corrupt.tflite"),
        ((model, garbage), "broken.png"),
        ((model, empty), "holds no images"),
        ((model, tmp_path / "nope.jpg"), "nope.jpg"),
    ]
    for args, message in cases:
        result, code, _ = _infer(*args, "--out", tmp_path / "out")
        assert code == 2, (args, result.stdout, result.stderr)
        assert message in result.stderr, (args, result.stderr)
    assert not (tmp_path / "out" / "broken_depth.png").exists()


@pytest.mark.slow
def test_a_model_whose_input_is_not_an_image_is_refused(tmp_path):
    import keras
    import tensorflow as tf

    from banet_tf.runtime.litert import DepthModel, ModelFileError

    inputs = keras.Input((10,), batch_size=1)
    model = keras.Model(inputs, keras.layers.Dense(2)(inputs))
    content = tf.lite.TFLiteConverter.from_keras_model(model).convert()
    path = tmp_path / "vector.tflite"
    path.write_bytes(content)
    with pytest.raises(ModelFileError, match=r"vector\.tflite: the input is not one RGB image tensor"):
        DepthModel(str(path))


@pytest.mark.slow
def test_kitti_submission_zip_without_tensorflow(exported, trained_run, tmp_path):
    folder, _ = exported
    data_root = json.loads((trained_run / "config.json").read_text())["data"]["data_root"]
    images_dir = os.path.join(data_root, "depth_selection", "test_depth_prediction_anonymous", "image")
    names = sorted(os.listdir(images_dir))
    out = tmp_path / "submission.zip"
    result, code, tf_imported = _infer(folder / "banet_int8.tflite", "--data-root", data_root, "--out", out,
                                       script=os.path.join(ROOT, "deploy", "kitti_submission.py"))
    assert code == 0, result.stdout + result.stderr
    assert tf_imported == "False"
    import zipfile

    with zipfile.ZipFile(out) as archive:
        assert sorted(archive.namelist()) == names  # flat, the benchmark's names
        from banet_tf.runtime.infer import predict_image
        from banet_tf.runtime.litert import DepthModel

        model = DepthModel(str(folder / "banet_int8.tflite"))
        for name in names:
            png = cv2.imdecode(np.frombuffer(archive.read(name), np.uint8), cv2.IMREAD_UNCHANGED)
            image = cv2.imread(os.path.join(images_dir, name))
            assert png.dtype == np.uint16 and png.shape == image.shape[:2]
            expected = predict_image(model, cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
            np.testing.assert_allclose(png / 256.0, expected, atol=0.5 / 256 + 1e-6)
    # A data root without the test set: a clear error, and no zip left behind.
    result, code, _ = _infer(folder / "banet_int8.tflite", "--data-root", tmp_path, "--out", tmp_path / "none.zip",
                             script=os.path.join(ROOT, "deploy", "kitti_submission.py"))
    assert code == 2 and "test_depth_prediction_anonymous" in result.stderr
    assert not (tmp_path / "none.zip").exists()


def test_breaches_are_two_sided_and_say_which_way():
    from banet_tf.deploy.parity import breaches

    def row(absrel, d25, silog):
        return {"delta": {"val": {"absrel": absrel, "d25": d25, "silog": silog}}}

    limits = {"absrel": 1.0, "d25": 1.0, "silog": 1.0}
    rows = {"keras": row(0, 0, 0), "int8": row(0.5, -0.5, 0.9), "qat_int8": row(-1.9, 5.3, -1.9)}
    found = breaches(rows, limits)
    assert found == ["qat_int8 on val: |delta AbsRel| 1.90 > 1.0 (better than float)",
                     "qat_int8 on val: |delta d25| 5.30 > 1.0 (better than float)"]
    rows["int8"] = row(1.2, -1.5, 1.1)
    assert breaches(rows, limits, gated=["val"])[:3] == [
        "int8 on val: |delta AbsRel| 1.20 > 1.0", "int8 on val: |delta d25| 1.50 > 1.0",
        "int8 on val: delta SILog +1.10 > +1.0"]
    assert breaches(rows, limits, gated=["middlebury"]) == []


def test_the_latency_cost_pairs_each_invocation_and_sets_aside_a_neighbours_burst():
    from banet_tf.deploy.parity import paired_cost
    from banet_tf.runtime.litert import paired_times_ms

    # The float layers cost 5 % in every pair; the machine drifts, and a neighbour slows 4 of 20
    # pairs' int8 model by half. The ratio of the two medians reads +8.7 %; each pair's own ratio, +5 %.
    base = np.linspace(4.0, 5.0, 20)
    selected = 1.05 * base
    selected[[1, 6, 11, 16]] *= 1.5
    assert np.median(selected) / np.median(base) - 1 > 0.08
    assert paired_cost(selected, base) == pytest.approx(0.05)
    assert paired_cost(base, base) == 0
    with pytest.raises(ValueError, match="one time per pair for both models; got 3 and 2"):
        paired_cost([1, 2, 3], [1, 2])
    # The two models run in turn, AB BA AB, after their warm-up: one time of each per pair.
    order = []
    times = paired_times_ms(lambda: order.append("a"), lambda: order.append("b"), pairs=4, warmup=2)
    assert "".join(order) == "aabb" + "abbaabba" and [len(t) for t in times] == [4, 4]


def test_the_cli_offers_exactly_the_formats_the_exporter_converts():
    from banet_tf.deploy import export, export_cli

    assert export_cli.FORMATS == export.FORMATS


@pytest.mark.slow
def test_the_float_layer_selection_rescues_a_model_with_one_outlier_layer(trained_run, tmp_path):
    import keras

    from banet_tf.config import from_dict
    from banet_tf.data.registry import index_dataset
    from banet_tf.deploy.export import convert, convert_with_report, export_saved_model
    from banet_tf.deploy.export_run import calibration_images
    from banet_tf.models.estimator import load_model

    model = load_model(str(trained_run / "best.keras"))
    data = from_dict(DataConfig, json.loads((trained_run / "config.json").read_text())["data"])
    images = calibration_images(index_dataset(data, "train", progress=False), data, 16)
    # One outlier layer: stage 5's feature module with 30 or 100 times its weights. Its map then spans that
    # many times the range of the four others, which share its int8 scale in the stack, and its own int8
    # steps are as much coarser (2.6-4.7 % median relative difference all-int8 at 100 times, 3.1 % at 30
    # times on one trained model, against 0.1 % unchanged).
    # The target is set below that, so that the selection runs whatever this briefly trained model gives.
    # The logits sum_i A_i f_i then follow A_5 f_5. The depth, 80 sigmoid(logit), hides every error where
    # it saturates: at the far end (a logit above 4, within 2 % of 80 m) and at the near end, where the
    # depth is under the relative difference's floor of 1e-6 m (a logit below -18). A median over pixels
    # half of which saturate reads nothing (0.0 % all-int8 was seen at the far end, 0.3 % with 46 % of the
    # pixels below -18 at 100 times). So the factor is the one of +-30 and +-100 that leaves the most
    # pixels between the two ends (all of them at +30 on one trained model, half at +100).
    conv = model.get_layer("d2s_feature_5_conv")
    logits = keras.Model(model.inputs, model.get_layer("depth_logits").output)
    kernel, batch = conv.kernel.numpy(), np.concatenate(list(images())[:4])

    def unsaturated(factor):  # the share of the pixels whose depth shows a logit error
        conv.kernel.assign(kernel * factor)
        values = logits.predict(batch, verbose=0)
        return float(np.mean((values > -18.0) & (values < 4.0)))

    shares = {factor: unsaturated(factor) for factor in (30.0, -30.0, 100.0, -100.0)}
    factor = max(shares, key=shares.get)
    conv.kernel.assign(kernel * factor)
    saved = export_saved_model(model, str(tmp_path / "saved_model"))
    float_content = convert(saved, "float32")
    target = 0.005
    content, on = convert_with_report(saved, "int8", images, float_content=float_content, target=target)
    on = {"selection": on.selection}
    # The selection's first step is the model without it: everything int8 but the float tail. The selection
    # then keeps float what carries the outlier: the map stacks it shares one int8 scale with, and its own
    # convolution where that still gains MIN_GAIN once the stacks are float. Which of the two does most
    # depends on the briefly trained model: the whole selection came to 0.6-0.77 of the all-int8 difference,
    # and on one model the stage-5 convolution gained nothing after the stacks (2.8043 % to 2.8042 %).
    from banet_tf.deploy.int8 import MIN_GAIN, selected

    alone = on["selection"][0]
    assert alone["tried"] is None and not alone["float_groups"], {k: v for k, v in alone.items() if k != "content"}
    assert alone["median_relative_difference"] > target, (alone["median_relative_difference"], factor, shares)
    final = selected(on["selection"])
    steps = [(step["tried"], step["kept"], step["median_relative_difference"]) for step in on["selection"]]
    assert {"D2S map stacks", "feature 1x1 conv, stage 5"} & set(final["float_groups"]), steps
    assert final["median_relative_difference"] <= 0.85 * alone["median_relative_difference"], steps
    kept = [step for step in on["selection"] if step["kept"]]
    for before, step in zip(kept, kept[1:], strict=False):  # every group kept gained MIN_GAIN at least
        assert step["median_relative_difference"] < (1 - MIN_GAIN) * before["median_relative_difference"], steps
    for step in on["selection"][1:]:  # and every group not kept did not
        if not step["kept"]:
            best = max((k for k in kept if on["selection"].index(k) < on["selection"].index(step)),
                       key=lambda k: on["selection"].index(k))
            assert step["median_relative_difference"] >= (1 - MIN_GAIN) * best["median_relative_difference"], steps
    # A convolution kept float computes in float from an int8 kernel (dynamic range): a quarter of the size.
    from ai_edge_litert.interpreter import Interpreter

    from banet_tf.runtime.litert import op_details

    interpreter = Interpreter(model_content=content)
    tensors = {t["index"]: t for t in interpreter.get_tensor_details()}
    (conv_op,) = [op for op in op_details(interpreter) if op["op_name"] == "CONV_2D"
                  and "/d2s_feature_5_conv" in tensors[op["outputs"][0]]["name"]]
    if "feature 1x1 conv, stage 5" in final["float_groups"]:
        assert tensors[conv_op["outputs"][0]]["dtype"] == np.float32, steps
    else:
        assert tensors[conv_op["outputs"][0]]["dtype"] == np.int8, steps
    assert tensors[conv_op["inputs"][1]]["dtype"] == np.int8


def test_a_group_that_helps_too_little_alone_is_tried_again_with_the_next(monkeypatch):
    # The selection's logic on a model of three groups whose differences are given: A alone gains 3 %
    # (under MIN_GAIN), B alone nothing, A and B together a third. Without the pending group, nothing
    # would stay float; the selection keeps A and B, then stops at the target.
    from banet_tf.deploy import int8

    differences = {(): 0.030, ("a",): 0.029, ("b",): 0.030, ("c",): 0.030, ("a", "b"): 0.025,
                   ("a", "b", "c"): 0.015}
    groups = lambda nodes: tuple(sorted({n.split("/")[1] for n in nodes} - {"out"}))  # noqa: E731
    monkeypatch.setattr(int8, "_quantize", lambda debugger, nodes, ranges: (tuple(nodes), []))
    monkeypatch.setattr(int8, "predictions", lambda content, images: content)
    monkeypatch.setattr(int8, "relative_difference", lambda depths, references: differences[groups(depths)])
    steps = int8.select_float(None, "float", [], candidates=[("A", "a"), ("B", "b"), ("C", "c")], target=0.02,
                              op_outputs=["m/a/x", "m/b/x", "m/c/x", "m/out"], ranges={})
    assert [(s["tried"], s["kept"]) for s in steps] == [(None, True), ("A", False), ("A + B", True), ("C", True)]
    assert int8.selected(steps)["float_groups"] == ["A", "B", "C"]
    # A group that does not bring the difference down at all is not carried on.
    differences[("a",)] = 0.031
    steps = int8.select_float(None, "float", [], candidates=[("A", "a"), ("B", "b"), ("C", "c")], target=0.02,
                              op_outputs=["m/a/x", "m/b/x", "m/c/x", "m/out"], ranges={})
    assert [(s["tried"], s["kept"]) for s in steps] == [(None, True), ("A", False), ("B", False), ("C", False)]


def test_the_relative_difference_is_the_median_over_every_pixel_of_every_image():
    from banet_tf.deploy.scoring import relative_difference

    reference = [np.full((2, 2), 10.0), np.full((1, 3), 4.0)]
    # 4 pixels 10 % off, 3 pixels 50 % off: the median of the seven is 10 %, the mean would be 27 %.
    depths = [np.array([[11.0, 9.0], [11.0, 9.0]]), np.array([[6.0, 2.0, 6.0]])]
    assert relative_difference(depths, reference) == pytest.approx(0.1)
    assert relative_difference(reference, reference) == 0


def test_the_float_tail_and_the_candidates_are_found_by_layer_name():
    from banet_tf.deploy.int8 import FLOAT_CANDIDATES, _float_tail, _of_layers

    outputs = ["m/backbone_1/conv", "m/d2s_feature_5_conv_1/convolution", "m/d2s_feature_5_d2s_1/DepthToSpace",
               "m/d2s_forward_local_planes_5_1/Reshape", "m/d2s_forward_maps_1/Relu;m/d2s_forward_out_bn_1/mul",
               "m/features_1/Add", "m/attention_logits_1/BiasAdd", "m/attention_1/Exp", "m/depth_logits_1/Sum",
               "StatefulPartitionedCall:0"]
    assert _float_tail(outputs) == ["m/attention_1/Exp", "m/depth_logits_1/Sum", "StatefulPartitionedCall:0"]
    candidates = dict(FLOAT_CANDIDATES)
    assert _of_layers(outputs, candidates["D2S map stacks"]) == outputs[2:6]
    assert _of_layers(outputs, candidates["feature 1x1 conv, stage 5"]) == [outputs[1]]
    assert _of_layers(outputs, candidates["feature 1x1 conv, stage 4"]) == []


def test_the_integer_only_files_layer_groups_are_found_by_layer_name():
    """Ops group by their Keras layer (the D2S branches and the attention's inputs as one each); the
    preprocessing and the tail are never tried in int8; the census line counts by type."""
    from banet_tf.deploy.integer import INT16_LAYERS, _layer, census_line
    from banet_tf.models.names import layer_group as _group

    scopes = ["m/backbone_1/conv;m/backbone_1/bn", "m/d2s_feature_5_conv_1/convolution",
              "m/d2s_feature_context_pool_1/MatMul", "m/attention_inputs_planes_2_pixels_1/Reshape",
              "m/preprocessing_1/sub", "m/depth_normalized_1/Sigmoid", "m/depth_1/mul", "StatefulPartitionedCall:0"]
    layers = [_layer(scope) for scope in scopes]
    assert layers == ["backbone", "d2s_feature_5_conv", "d2s_feature_context_pool", "attention_inputs_planes_2_pixels",
                      "preprocessing", "depth_normalized", "depth", None]
    assert [_group(layer) for layer in layers[:4]] == ["backbone", "d2s_feature", "d2s_feature", "attention_inputs"]
    assert set(layers[4:7]) < set(INT16_LAYERS) and {"attention", "attention_logits"} < set(INT16_LAYERS)
    counts = {"CONV_2D int8": 3, "CAST int16": 1, "LOGISTIC int16": 1}
    assert census_line(counts) == "2 int16 ops, 3 int8 ops, no float op"
    assert census_line({"CONV_2D int8": 3, "EXP float32": 1}) == "3 int8 ops, 1 float ops"


@pytest.mark.filterwarnings("ignore:Statistics for quantized inputs were expected")  # the calibration sets them
@pytest.mark.parametrize("dtype", ["int8", "uint8"])
def test_the_runtime_quantizes_integer_inputs_by_their_scale_and_zero_point(dtype, tmp_path):
    """A model with a signed (or unsigned) int8 input: the runtime quantizes [0, 255] RGB with the input's
    own scale and zero point, and dequantizes an integer output, as a float model of the same graph computes."""
    import tensorflow as tf

    from banet_tf.runtime.litert import DepthModel

    kernel = tf.constant(np.random.default_rng(3).normal(0, 0.01, (3, 3, 3, 1)).astype("float32"))

    @tf.function(input_signature=[tf.TensorSpec((1, 16, 16, 3), tf.float32)])
    def f(x):
        return tf.nn.sigmoid(tf.nn.conv2d(x, kernel, 1, "SAME")) * 10.0

    def converter():
        return tf.lite.TFLiteConverter.from_concrete_functions([f.get_concrete_function()], f)

    float_path = tmp_path / "float.tflite"
    float_path.write_bytes(converter().convert())
    rng = np.random.default_rng(4)
    quantized = converter()
    quantized.optimizations = [tf.lite.Optimize.DEFAULT]
    quantized.representative_dataset = lambda: ([rng.uniform(0, 255, (1, 16, 16, 3)).astype("float32")]
                                                for _ in range(16))
    quantized.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    quantized.inference_input_type = quantized.inference_output_type = getattr(tf, dtype)
    int_path = tmp_path / f"{dtype}.tflite"
    int_path.write_bytes(quantized.convert())

    model = DepthModel(str(int_path))
    assert model.input_dtype == np.dtype(dtype)
    scale, zero_point = model.input_scale, model.input_zero_point
    assert scale > 0 and (zero_point == -128 if dtype == "int8" else zero_point == 0), (scale, zero_point)
    image = rng.uniform(0, 255, (16, 16, 3))
    image[0, 0] = (0.0, 255.0, 127.6)
    quantized_input = model._quantized_input(image)
    info = np.iinfo(dtype)
    expected = np.clip(np.round(image / scale + zero_point), info.min, info.max).astype(dtype)
    np.testing.assert_array_equal(quantized_input, expected)
    assert quantized_input[0, 0, 0] == info.min and quantized_input[0, 0, 1] == info.max
    depth = model.predict(image)
    assert depth.dtype == np.float32 and depth.shape == (16, 16)
    reference = DepthModel(str(float_path)).predict(image)
    # The two agree to a few of the integer output's steps (int8 weights and activations add their own).
    step = model.output_scale
    assert 0 < step < 0.1
    assert np.abs(depth - reference).max() < 12 * step and np.abs(depth - reference).mean() < 2 * step


def _encoded(array: np.ndarray) -> str:
    import base64

    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode()


def _decoded(text: str, shape, dtype=np.float32) -> np.ndarray:
    import base64

    return np.frombuffer(base64.b64decode(text), dtype).reshape(shape)


def _page_call(function: str, **arguments) -> str:
    return f"window.banet.{function}({json.dumps(arguments)})"


@pytest.mark.slow
def test_the_export_measures_where_webgpu_runs_each_files_ops(exported):
    from conftest import require_browser

    require_browser()
    folder, result = exported
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = json.loads((folder / "export.json").read_text())
    assert report["webgpu"]["measured"] and report["webgpu"]["runtime"].startswith("LiteRT.js ")
    for fmt in ("float32", "int8", "qat_int8"):
        placement = report["files"][fmt]["webgpu"]
        assert placement["gpu"] + placement["cpu"] == placement["ops"] > 0, (fmt, placement)
        assert f"banet_{fmt}.tflite on WebGPU: " in result.stdout
    # float32 takes the head forms a GPU delegate runs whole, and does; the export says what they cost.
    assert report["files"]["float32"]["webgpu"]["fully"], report["files"]["float32"]["webgpu"]
    assert "gpu" in report["forms"]["float32"]["chosen"]["attention"]
    assert "GPU-delegate compatible" not in result.stdout


@pytest.mark.slow
def test_the_browser_gives_the_python_runtimes_depth_on_wasm_and_webgpu(exported, tmp_path):
    from conftest import require_browser

    require_browser()
    from banet_tf.data.middlebury import load_motorcycle
    from banet_tf.runtime.browser import BrowserPage
    from banet_tf.runtime.imaging import fit_to_input
    from banet_tf.runtime.infer import predict_image
    from banet_tf.runtime.litert import DepthModel

    folder, _ = exported
    rgb = np.ascontiguousarray(load_motorcycle()[0])
    h, w = rgb.shape[:2]
    runs = [("banet_float32.tflite", "wasm", None), ("banet_int8.tflite", "wasm", None),
            ("banet_int8.tflite", "wasm", 2000.0), ("banet_float32.tflite", "webgpu", None)]
    png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1]
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
    expressions = [_page_call("predictEncoded", model=name, backend=backend, threads=2, rgb=_encoded(rgb), width=w,
                              height=h, focalPx=focal) for name, backend, focal in runs]
    expressions += [_page_call("decodeEncoded", bytes=_encoded(png), name="photo.png", type="image/png"),
                    _page_call("decodeEncoded", bytes=_encoded(jpeg), name="photo.jpg", type="image/jpeg")]
    with BrowserPage(str(folder)) as page:
        out = page.evaluate(expressions, query="model=banet_float32.tflite&backend=wasm")
    assert out["exceptions"] == [], out["exceptions"]
    network_input, _ = fit_to_input(rgb, (96, 320))
    for (name, backend, focal), answer in zip(runs, out["results"], strict=False):
        assert answer["ok"], (name, backend, answer)
        model = DepthModel(str(folder / name), threads=2)
        expected = predict_image(model, rgb, focal)
        depth = _decoded(answer["value"]["depth"], (h, w))
        network = _decoded(answer["value"]["network"], (96, 320))
        # The network on the same fitted pixels, then the whole page: fitting, network, mapping back, camera.
        if backend == "wasm":
            np.testing.assert_allclose(network, model.predict(network_input), rtol=0, atol=1e-4)
            np.testing.assert_allclose(depth, expected, rtol=0, atol=1e-4)
        else:
            assert answer["value"]["placementOf"]["fully"], answer["value"]["placementOf"]
            np.testing.assert_allclose(depth, expected, rtol=1e-3, atol=0)
    # The browser's decoders: PNG exactly OpenCV's pixels; JPEG within the decoders' rounding.
    decoded_png, decoded_jpeg = (answer["value"] for answer in out["results"][len(runs):])
    assert (decoded_png["width"], decoded_png["height"]) == (w, h)
    np.testing.assert_array_equal(_decoded(decoded_png["rgb"], (h, w, 3), np.uint8), rgb)
    opencv_jpeg = cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(int)
    difference = np.abs(_decoded(decoded_jpeg["rgb"], (h, w, 3), np.uint8).astype(int) - opencv_jpeg)
    assert difference.mean() < 1.0 and difference.max() <= 16, (difference.mean(), difference.max())


def _flipped(content: bytes, at: int) -> bytes:
    changed = bytearray(content)
    changed[at] ^= 0x01
    return bytes(changed)


@pytest.mark.slow
def test_the_page_reports_bad_input_and_a_missing_gpu_on_the_page(exported, tmp_path):
    from conftest import require_browser

    require_browser()
    import keras
    import tensorflow as tf

    from banet_tf.runtime.browser import BrowserPage

    folder, _ = exported
    inputs = keras.Input((10,), batch_size=1)
    vector = tf.lite.TFLiteConverter.from_keras_model(keras.Model(inputs, keras.layers.Dense(2)(inputs))).convert()
    real = (folder / "banet_float32.tflite").read_bytes()
    files = [("openPhoto", b"not an image at all", "notes.png", "notes.png is not an image this browser can decode"),
             ("openTflite", b"\x00" * 64, "random.tflite", "random.tflite is not a .tflite model"),
             ("openTflite", vector, "vector.tflite", "vector.tflite is not a BANet depth model: its input is 1x10"),
             ("openTflite", real[: len(real) // 3], "cut.tflite", "cut.tflite: "),
             ("openTflite", _flipped(real, len(real) // 2), "changed.tflite",
              "changed.tflite: its content does not match the digest its export recorded (the file is damaged or "
              "was changed)")]
    expressions = []
    for function, content, name, _ in files:
        expressions += [_page_call(function, bytes=_encoded(np.frombuffer(content, np.uint8)), name=name),
                        "window.banet.errorText()"]
    with BrowserPage(str(folder)) as page:
        out = page.evaluate([*expressions, "window.banet.readModel('banet_int8.tflite')"],
                            query="model=banet_int8.tflite&backend=wasm")
    assert out["exceptions"] == [], out["exceptions"]
    for i, (_, _, name, message) in enumerate(files):
        answer, shown = out["results"][2 * i: 2 * i + 2]
        assert not answer["ok"] and message in answer["error"] and shown == answer["error"], (name, answer, shown)
    assert out["results"][-1]["value"]["digest"] == "holds", out["results"][-1]
    # Without WebGPU the page says so, and runs on WASM.
    with BrowserPage(str(folder), webgpu=False) as page:
        out = page.evaluate(["window.banet.webgpuStatus()", "window.banet.errorText()", "window.banet.choice()"],
                            query="model=banet_int8.tflite&backend=webgpu")
    status, shown, choice = out["results"]
    assert not status["available"] and "WebGPU is not available here" in shown, (status, shown)
    assert choice == {"model": "banet_int8.tflite", "backend": "wasm"} and out["exceptions"] == []


@pytest.mark.slow
def test_the_pages_default_is_the_fastest_file_on_the_backend_it_finds(exported):
    from conftest import require_browser

    require_browser()
    from banet_tf.runtime.browser import BrowserPage

    folder, _ = exported
    with BrowserPage(str(folder)) as page:
        out = page.evaluate(["window.banet.choice()", "window.banet.timings()"], query="backend=wasm")
    choice, rows = out["results"]
    assert {row[0] for row in rows} == {"banet_float32.tflite", "banet_int8.tflite", "banet_integer.tflite",
                                        "banet_qat_int8.tflite"}
    # LiteRT.js's WASM build has no int16 kernels: the integer-only file (an NPU's) is listed with the reason,
    # and the choice is among the files that run.
    errors = {row[0]: row[2] for row in rows if not re.fullmatch(r"[0-9.]+", str(row[2]))}
    assert list(errors) == ["banet_integer.tflite"] and "INT16 is not supported" in errors["banet_integer.tflite"]
    fastest = min((row for row in rows if row[0] not in errors), key=lambda row: float(row[2]))
    assert choice == {"model": fastest[0], "backend": "wasm"} and out["exceptions"] == []
