"""`deploy/export_tflite.py`: SavedModel and TFLite export of a trained run, with a parity report.

    python deploy/export_tflite.py                      # the newest run under runs/
    python deploy/export_tflite.py --run runs/kitti_full_mobilenet_v2 --formats float32 int8

Writes `<run>/export/`: `saved_model/` (signature `serving_default`, static
(1, H, W, 3) float32 RGB in [0, 255] to (1, H, W, 1) metres),
`banet_<format>.tflite` for each format (with `--qat` also
`banet_qat_int8.tflite`, fine-tuned with fake quantization in its own process,
and `qat.json`; the depth scale of both int8 files is corrected against the
float32 depth on training images, `banet_tf.deploy.depth_scale`),
`export.json` (ops, input/output
types of each file, and where LiteRT.js's WebGPU runtime puts its ops,
measured in headless Chromium where it is at hand), and the parity report
`parity.json` / `parity.md`: the Keras model, the float32 `.tflite` and each
quantized one scored with the same metric code on the run's validation split
and on the real Middlebury scene, with size, LiteRT latency and each metric's
delta against the Keras model. Exits 1 when a quantized model breaches a
threshold, 2 on bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from banet_tf import fileio
from banet_tf.commands import child_environment, module_command, prog
from banet_tf.deploy import input_grid, output_ranges, qat_options
from banet_tf.errors import run

# `export.FORMATS`, repeated so that `--help` and argument errors do not wait for TensorFlow
# to load (a test checks that the two agree).
FORMATS = ("float32", "float16", "dynamic", "int8", "int8_gpu", "integer")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog=prog("python deploy/export_tflite.py"), description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--run", help="a run folder of training/fit.py (default: the newest under --runs)")
    source.add_argument("--model", help="a .keras model; its data comes from --dataset/--data-root")
    parser.add_argument("--runs", default="runs", help="where to look for the newest run (default runs)")
    parser.add_argument("--dataset", choices=("kitti", "diode", "csv"), help="dataset layout (with --model)")
    parser.add_argument("--data-root", help="dataset folder (with --model)")
    parser.add_argument("--split", help="split for the parity report (default: the run's validation split)")
    parser.add_argument("--out", help="export folder (default: <run>/export, or <model folder>/export)")
    parser.add_argument("--formats", nargs="+", default=list(FORMATS), choices=FORMATS,
                        help="post-training formats to write (default: all six; int8_gpu is int8 with the head "
                             "forms a GPU runs whole, written only where int8's own leave ops to the CPU; integer "
                             "has no float op, int8 weights and int8 or int16 activations, for an NPU)")
    parser.add_argument("--calibration-samples", type=int, default=64,
                        help="int8 calibration images from the run's training split (default 64)")
    parser.add_argument("--qat", action="store_true",
                        help="also quantization-aware fine-tuning (tfmot, in its own process) and its int8 export")
    qat_options.add_arguments(parser, prefix="qat-")
    parser.add_argument("--parity-samples", type=int, default=None,
                        help="score the first N samples of the split only (default: all)")
    parser.add_argument("--max-absrel-delta", type=float, default=1.0,
                        help="largest |AbsRel delta| of a quantized model, in points (default 1.0)")
    parser.add_argument("--max-d25-delta", type=float, default=1.0,
                        help="largest |d25 delta| of a quantized model, in points (default 1.0)")
    parser.add_argument("--max-silog-delta", type=float, default=1.0,
                        help="largest SILog increase of a quantized model (default 1.0)")
    parser.add_argument("--gate-on", choices=("split", "all"), default="split",
                        help="which scores the thresholds gate: the dataset split (default), or also the "
                             "Middlebury scene, which is always reported (a model trained on streets is off-domain "
                             "indoors, where its AbsRel is in the hundreds and point thresholds say little)")
    parser.add_argument("--threads", type=int, default=2, help="LiteRT threads for latency (default 2)")
    parser.add_argument("--latency-runs", type=int, default=20,
                        help="timed invocations per model in the parity table (default 20); the latency cost of "
                             "the int8 model's float layers is timed over max(this, 1000) pairs")
    parser.add_argument("--no-parity", action="store_true", help="export only, without the parity report")
    parser.add_argument("--gpu-placement", choices=("auto", "off"), default="auto",
                        help="auto (default): measure where LiteRT.js's WebGPU runtime puts each file's ops, in "
                             "headless Chromium (web/, needs Chromium, Node and `npm ci` in web/; where they are "
                             "absent export.json says placement was not measured); off: do not measure")
    parser.add_argument("--int8-target", type=float, default=2.0,
                        help="the median relative difference (%%) of the int8 depth from the float32 depth, on "
                             "calibration images, below which the float-layer selection stops (default 2)")
    parser.add_argument("--depth-scale-samples", type=int, default=128,
                        help="training images on whose ground-truth pixels the int8 and QAT int8 depth's mean scale "
                             "error against the float32 depth is measured, then folded into the final scaling to "
                             "metres (banet_tf.deploy.depth_scale; default 128; 0 leaves the scale as converted)")
    parser.add_argument("--all-int8", action="store_true",
                        help="int8 without the float-layer selection: everything int8 but Eq. 2-3, the sigmoid and "
                             "the metres (by default, groups of layers stay float while the int8 depth differs from "
                             "the float32 depth by more than --int8-target on calibration images)")
    args = parser.parse_args(argv)
    # float32 first: int8 needs it, and parity compares against it; int8_gpu's forms come from int8's timings.
    args.formats = ["float32", *(fmt for fmt in FORMATS[1:] if fmt in args.formats)]
    for name in ("calibration_samples", "threads", "latency_runs"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.depth_scale_samples < 0:
        parser.error(f"--depth-scale-samples must be >= 0, got {args.depth_scale_samples}")
    qat_options.check(parser, args, prefix="qat-")
    if args.latency_runs < 20:
        parser.error("--latency-runs must be at least 20 for a stable median")
    if not args.int8_target > 0:
        parser.error(f"--int8-target must be > 0 (a percentage), got {args.int8_target}")
    if args.parity_samples is not None and args.parity_samples < 1:
        parser.error(f"--parity-samples must be >= 1, got {args.parity_samples}")
    return parser, args


def _sources(parser, args):
    """`(model_path, model or None, data_config, train_split, val_split, out_dir, loss)`.

    `loss` is `{"loss": name, "variance_focus": lambda}`, the run's training loss (for QAT).
    """
    from banet_tf.config import DataConfig, from_dict

    if args.model:
        if not (args.dataset and args.data_root):
            parser.error("--model needs --dataset and --data-root (calibration and parity read that data)")
        if not os.path.isfile(args.model):
            parser.error(f"model file not found: {args.model}")
        from banet_tf.models.estimator import load_model
        from banet_tf.training.evaluation import data_config_for_model, default_eval_split

        model = load_model(args.model)
        data = data_config_for_model(model, args.dataset, args.data_root)
        val = args.split or default_eval_split(args.dataset)
        out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.model)), "export")
        loss = {"loss": "silog" if args.dataset == "kitti" else "l1", "variance_focus": 0.85}
        return args.model, model, data, "train", val, out, loss
    try:
        run = args.run or fileio.latest_run(args.runs)
    except FileNotFoundError as error:
        parser.error(str(error))
    config_path, model_path = os.path.join(run, "config.json"), os.path.join(run, "best.keras")
    for path in (config_path, model_path):
        if not os.path.isfile(path):
            parser.error(f"{run} is not a finished run: no {os.path.basename(path)}")
    with open(config_path) as f:
        saved = json.load(f)
    data = from_dict(DataConfig, saved["data"])
    val = args.split or saved["train"]["val_split"]
    loss = {"loss": saved["train"]["loss"], "variance_focus": saved["train"]["variance_focus"]}
    return model_path, None, data, data.split, val, args.out or os.path.join(run, "export"), loss


def run_qat(args, model_path: str, data, train_split: str, loss: dict, out_path: str, report_path: str,
            float_groups=(), layer_forms=None) -> int:
    """Runs `banet_tf.deploy.qat` in its own process (tfmot turns tf.keras into tf_keras process-wide).

    `float_groups`: the names (`int8.FLOAT_CANDIDATES`) of what the int8
    export kept float; the QAT model keeps them float too. `layer_forms`:
    `forms.qat_forms` of int8's choice, which the QAT model takes too.
    """
    import dataclasses
    import subprocess

    from banet_tf.deploy.int8 import FLOAT_CANDIDATES

    command = [*module_command("banet_tf.deploy.qat"), "--model", model_path,
               "--data", json.dumps(dataclasses.asdict(data)), "--split", train_split, "--out", out_path,
               "--report", report_path, "--loss", loss["loss"], "--variance-focus", str(loss["variance_focus"]),
               *qat_options.forwarded(args, prefix="qat-"),
               "--calibration-samples", str(min(args.calibration_samples, 16))]
    patterns = dict(FLOAT_CANDIDATES)
    if float_groups:
        command += ["--float-layers", "|".join(f"(?:{patterns[name]})" for name in float_groups)]
    if layer_forms:
        command += ["--forms", json.dumps(layer_forms)]
    print(f"  QAT: {args.qat_steps} steps of fake-quantized fine-tuning in its own process", flush=True)
    return subprocess.call(command, env=child_environment())


def calibration_images(index, data, count: int):
    """A callable giving `count` (1, H, W, 3) float32 images of the split's eval path, in a fixed order."""
    import numpy as np

    from banet_tf.data.pipeline import build_dataset

    index = index.head(count)

    def images():
        for batch in build_dataset(index, data, "calibration", 1):
            yield np.asarray(batch["image"], np.float32)

    return images


def ground_truth_pixels(index, data, count: int):
    """`(images, masks)`: `count` (1, H, W, 3) float32 images of the split's eval path, and the (H, W) pixels
    of each that have ground truth at the network's resolution."""
    import numpy as np

    from banet_tf.data.pipeline import build_dataset

    images, masks = [], []
    for batch in build_dataset(index.head(count), data, "eval", 1):  # each batch's full-size ground truth let go
        images.append(np.asarray(batch["image"], np.float32))
        masks.append(np.asarray(batch["mask"])[0, ..., 0] > 0)
    return images, masks


def print_selection(report: dict, fmt: str = "int8") -> None:
    """One line per step of an integer format's float-layer selection."""
    for step in report["selection"]:
        tried = "all int8 but the float tail" if step["tried"] is None else \
            f"{step['tried']} float{'' if step['kept'] else ' (not kept: it does not help)'}"
        print(f"  {fmt}, {tried}: median |int8 - float32| / float32 "
              f"{100 * step['median_relative_difference']:.2f} % on calibration images", flush=True)


def main(argv=None) -> int:
    """Export, then the parity report, then the gate: 0, 1 for a parity breach; a bad model raises ExportError."""
    parser, args = parse_args(argv)
    model_path, model, data, train_split, val_split, out, loss = _sources(parser, args)

    from banet_tf.data.pipeline import naming_bad_files
    from banet_tf.data.registry import index_dataset
    from banet_tf.deploy.export import input_size_of
    from banet_tf.models.estimator import load_model

    model = model or load_model(model_path)
    input_size = input_size_of(model)
    print(f"exporting {model_path} ({model.name}, {input_size[0]}x{input_size[1]}) to {out}")
    # Calibration, the depth scale and the parity report read these splits' files.
    train_index = index_dataset(data, train_split)
    val_index = None if args.no_parity else index_dataset(data, val_split)
    with naming_bad_files(*filter(None, [train_index, val_index])):
        files, int8_report, all_int8, depth_scales = export_all(args, model, model_path, data, train_split,
                                                                train_index, loss, out)
        if args.no_parity:
            return 0
        from banet_tf.deploy.parity import write_parity

        failed = write_parity(args, model, model_path, data, val_index, files, input_size, int8_report, all_int8,
                              out, depth_scales)
    for line in failed:
        print(f"parity breach: {line}", file=sys.stderr)
    return 1 if failed else 0


def _file_info(content: bytes) -> dict:
    from banet_tf.deploy.export import gpu_compatibility, inspect_tflite

    return {**inspect_tflite(content), "gpu_delegate": gpu_compatibility(content), "size_bytes": len(content)}


def training_description(data, train_split: str, model_path: str) -> dict:
    """The training data a model's files name: dataset, split and the camera (`banet_tf.data.camera`).

    The camera is the one training recorded beside the model (`camera.json`);
    for a model without it, that of the training split's samples.
    """
    from banet_tf.data.camera import read_camera, training_camera
    from banet_tf.data.registry import index_dataset

    camera = read_camera(os.path.dirname(os.path.abspath(model_path)))
    if camera is None:  # a run from before camera.json: the focal lengths come from the files beside the images
        headers = dataclasses.replace(data, validation="headers")
        camera = training_camera(index_dataset(headers, train_split).samples, data.downsample)
    return {"dataset": data.dataset, "split": train_split, **camera}


def _factor(depth_scales: dict, fmt: str) -> float | None:
    """The depth scale factor applied to `fmt`'s file, or None."""
    return depth_scales[fmt]["factor"] if fmt in depth_scales else None


def export_all(args, model, model_path, data, train_split, train_index, loss, out):
    """Writes the SavedModel, each `--formats` `.tflite` (and QAT's) and `export.json` to `out`.

    What needs no keeping (the SavedModels of int8's or int8_gpu's head
    forms, where they differ from float32's) goes to a temporary folder,
    removed at the end.

    Returns:
        `(files, int8_report, all_int8, depth_scales)`: the `.tflite` path of
        each format, the int8 selection's report (empty without int8), the
        all-int8 model's content when the selection kept something float
        (else None), and the depth scale correction of int8 and QAT int8
        (`depth_scale.correct_depth_scale`'s reports; empty with
        `--depth-scale-samples 0`).

    Raises:
        ExportError: a format that cannot be exported for a device, or QAT failed.
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="banet_export_") as scratch:
        return _export_all(args, model, model_path, data, train_split, train_index, loss, out, scratch)


def _write_integer(model, forms, scratch, calibration, training, out) -> tuple[str, dict]:
    """Writes `banet_integer.tflite` (`banet_tf.deploy.integer`); returns its path and its `export.json` entry."""
    from banet_tf.deploy.export import model_description
    from banet_tf.deploy.integer import census_line, export_integer
    from banet_tf.runtime import metadata

    result = export_integer(model, forms["integer"]["chosen"], scratch, calibration)
    content = metadata.embed(result.content, model_description(model, "integer", result.content, training,
                                                               result.int8_groups))
    path = os.path.join(out, "banet_integer.tflite")
    fileio.write_bytes(path, content)
    print(f"  {os.path.basename(path)}: {len(content) / 1e6:.2f} MB, {census_line(result.census)}", flush=True)
    return path, {**_file_info(content), **result.report()}


def _export_all(args, model, model_path, data, train_split, train_index, loss, out, scratch):
    """`export_all`, with `scratch` a temporary folder."""
    from banet_tf.deploy import fold
    from banet_tf.deploy.export import (
        INTEGER,
        ExportError,
        convert,
        export_saved_models,
        input_size_of,
        int8_float_reference,
        model_description,
    )
    from banet_tf.deploy.forms import choose_export_forms, qat_forms
    from banet_tf.deploy.int8 import selected
    from banet_tf.deploy.placement import gpu_placement
    from banet_tf.runtime import metadata

    training = training_description(data, train_split, model_path)
    folded = fold.fold_output_batchnorms(model)
    print(f"  output BNs, {fold.describe(folded)}")
    forms, formats = choose_export_forms(model, args.formats, args.threads, args.qat)
    saved_models = export_saved_models(model, out, forms, scratch)
    others: dict[str, list[str]] = {}  # the SavedModels in scratch, and the formats converted from each
    for fmt, folder in saved_models.items():
        if folder != saved_models["float32"]:
            others.setdefault(os.path.basename(folder), []).append(fmt)
    print("  saved_model/ written" + "".join(f"; {', '.join(formats)} from a SavedModel with {choice}'s forms"
                                             for choice, formats in others.items()))
    calibration = calibration_images(train_index, data, args.calibration_samples) \
        if {*INTEGER, "integer"} & set(formats) else None
    files, report = {}, {"model": os.path.abspath(model_path), "input_size": list(input_size_of(model)),
                         "output_batchnorms": folded, "forms": forms, "files": {}}
    integer_reports: dict = {fmt: {} for fmt in INTEGER if fmt in formats}  # convert's report of each
    int8_report = integer_reports.get("int8", {})
    depth_scales: dict = {}
    reference: list = []  # training images, their float32 depth and ground-truth pixels: once for int8 and QAT
    float_content = None

    def corrected(fmt, content):
        """`content` with its depth scale corrected against float32 on training images."""
        from banet_tf.deploy import depth_scale
        from banet_tf.deploy.scoring import predictions

        if not args.depth_scale_samples:
            return content
        if not reference:
            images, masks = ground_truth_pixels(train_index, data, args.depth_scale_samples)
            reference.extend([images, predictions(float_content, images), masks])
        content, depth_scales[fmt] = depth_scale.correct_depth_scale(content, *reference)
        print(f"  {fmt}: {depth_scale.describe(depth_scales[fmt])}", flush=True)
        return content

    for fmt in (fmt for fmt in formats if fmt != "integer"):
        integer = integer_reports.get(fmt)
        float_reference = int8_float_reference(saved_models, float_content, fmt) if integer is not None else None
        content = convert(saved_models[fmt], fmt, calibration, float_content=float_reference,
                          select=not args.all_int8, report=integer, target=args.int8_target / 100.0)
        if fmt == "float32":
            float_content = content
        if integer is not None:
            print_selection(integer, fmt)
            print(f"  {fmt}: {input_grid.describe(integer['input_grid'])}", flush=True)
            print(f"  {fmt}: {output_ranges.describe(integer['own_ranges'])}", flush=True)
            content = corrected(fmt, content)
        float_groups = selected(integer["selection"])["float_groups"] if integer is not None else ()
        content = metadata.embed(content, model_description(model, fmt, content, training, float_groups,
                                                            _factor(depth_scales, fmt)))
        files[fmt] = os.path.join(out, f"banet_{fmt}.tflite")
        fileio.write_bytes(files[fmt], content)
        info = report["files"][fmt] = _file_info(content)
        analyzer = "no GPU-delegate warning" if info["gpu_delegate"]["compatible"] else \
            f"{len(info['gpu_delegate']['warnings'])} GPU-delegate warning(s)"
        print(f"  {os.path.basename(files[fmt])}: {len(content) / 1e6:.2f} MB, {info['input']['dtype']} in, "
              f"{sum(info['ops'].values())} builtin ops, {analyzer} from TF's Analyzer (not a GPU runtime)")
    if "integer" in formats:
        files["integer"], report["files"]["integer"] = _write_integer(model, forms, scratch, calibration, training,
                                                                      out)
    if args.qat:
        path = os.path.join(out, "banet_qat_int8.tflite")
        kept = selected(int8_report["selection"])["float_groups"] if int8_report else ()
        code = run_qat(args, model_path, data, train_split, loss, path, os.path.join(out, "qat.json"), kept,
                       qat_forms(forms["int8"]["chosen"]))
        if code:
            raise ExportError(f"QAT failed (exit {code}); see its output above")
        with open(path, "rb") as f:
            content = corrected("qat_int8", f.read())
        content = metadata.embed(content, model_description(model, "qat_int8", content, training, kept,
                                                            _factor(depth_scales, "qat_int8")), path)
        fileio.write_bytes(path, content)
        report["files"]["qat_int8"] = _file_info(content)
        files["qat_int8"] = path
    all_int8 = None
    for fmt, integer in integer_reports.items():
        # int8's all-int8 model, timed beside the result when the selection kept something float.
        first = integer["selection"][0].pop("content")
        if fmt == "int8":
            all_int8 = None if selected(integer["selection"]) is integer["selection"][0] else first
        report["files"][fmt]["float_selection"] = integer["selection"]
        report["files"][fmt]["input_grid"] = integer["input_grid"]
        report["files"][fmt]["own_ranges"] = integer["own_ranges"]
    for fmt, scale in depth_scales.items():
        report["files"][fmt]["depth_scale"] = scale
    report["webgpu"] = gpu_placement(args.gpu_placement, out, files, report["files"])
    fileio.write_json(os.path.join(out, "export.json"), report)
    return files, int8_report, all_int8, depth_scales


if __name__ == "__main__":
    sys.exit(run(main))
