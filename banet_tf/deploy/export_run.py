"""The export of one trained model to its folder, step by step (`deploy/export_tflite.py` runs it).

1. the output BNs folded (`fold`) and the head's forms timed and chosen (`forms.choose_export_forms`);
2. the SavedModel of each form choice (`export.export_saved_models`);
3. each `.tflite` format converted (`export.convert`; the integer formats calibrated, their float layers
   selected, their depth scale corrected, `depth_scale`), described (`runtime.metadata`) and written;
4. the integer-only file (`integer`), and QAT's file in its own process (`qat`);
5. where a GPU runtime puts each file's ops (`placement`), and `export.json`.

`ExportOptions` holds what the command line decides; `export_model` returns an `ExportResult`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import tempfile
import time

import numpy as np

from banet_tf import fileio
from banet_tf.commands import child_environment, module_command
from banet_tf.data.camera import read_camera, training_camera
from banet_tf.data.pipeline import build_dataset
from banet_tf.data.registry import index_dataset
from banet_tf.deploy import depth_scale, fold, input_grid, output_ranges
from banet_tf.deploy.export import (
    INTEGER,
    ExportError,
    convert_with_report,
    export_saved_models,
    gpu_compatibility,
    input_size_of,
    inspect_tflite,
    int8_float_reference,
    model_description,
)
from banet_tf.deploy.forms import choose_export_forms, qat_forms
from banet_tf.deploy.int8 import FLOAT_CANDIDATES, Int8Report
from banet_tf.deploy.integer import census_line, export_integer
from banet_tf.deploy.placement import gpu_placement
from banet_tf.deploy.scoring import predictions
from banet_tf.runtime import metadata


@dataclasses.dataclass(frozen=True)
class ExportOptions:
    """What to write and how. `formats` starts with float32 (int8 needs it, and parity compares with it);
    `int8_target` is a fraction (0.02: 2 %); `qat_flags` are passed on to `python -m banet_tf.deploy.qat`."""

    formats: tuple[str, ...]
    calibration_samples: int = 64
    threads: int = 2
    all_int8: bool = False
    int8_target: float = 0.02
    depth_scale_samples: int = 128
    gpu_placement: str = "auto"
    qat: bool = False
    qat_steps: int = 100
    qat_flags: tuple[str, ...] = ()
    head_forms: str = "timed"  # or "fixed": `forms.FIXED_FORMS`, untimed, for files that reproduce bit for bit


@dataclasses.dataclass
class ExportResult:
    """`files`: the `.tflite` path of each format. `int8_report`: the int8 conversion's report (None without
    int8). `all_int8`: the all-int8 model's content where the selection kept something float, else None.
    `depth_scales`: the depth scale correction of each integer file that had one (`depth_scale`)."""

    files: dict[str, str]
    int8_report: Int8Report | None
    all_int8: bytes | None
    depth_scales: dict


def calibration_images(index, data, count: int):
    """A callable giving `count` (1, H, W, 3) float32 images of the split's eval path, in a fixed order."""
    index = index.head(count)

    def images():
        for batch in build_dataset(index, data, "calibration", 1):
            yield np.asarray(batch["image"], np.float32)

    return images


def ground_truth_pixels(index, data, count: int):
    """`(images, masks)`: `count` (1, H, W, 3) float32 images of the split's eval path, and the (H, W) pixels
    of each that have ground truth at the network's resolution."""
    images, masks = [], []
    for batch in build_dataset(index.head(count), data, "eval", 1):  # each batch's full-size ground truth let go
        images.append(np.asarray(batch["image"], np.float32))
        masks.append(np.asarray(batch["mask"])[0, ..., 0] > 0)
    return images, masks


def training_description(data, train_split: str, model_path: str) -> dict:
    """The training data a model's files name: dataset, split and the camera (`banet_tf.data.camera`).

    The camera is the one training recorded beside the model (`camera.json`);
    for a model without it, that of the training split's samples.
    """
    camera = read_camera(os.path.dirname(os.path.abspath(model_path)))
    if camera is None:  # a run from before camera.json: the focal lengths come from the files beside the images
        headers = dataclasses.replace(data, validation="headers")
        camera = training_camera(index_dataset(headers, train_split).samples, data.downsample)
    return {"dataset": data.dataset, "split": train_split, **camera}


def print_selection(report: Int8Report, fmt: str = "int8") -> None:
    """One line per step of an integer format's float-layer selection."""
    for step in report.selection:
        tried = "all int8 but the float tail" if step["tried"] is None else \
            f"{step['tried']} float{'' if step['kept'] else ' (not kept: it does not help)'}"
        print(f"  {fmt}, {tried}: median |int8 - float32| / float32 "
              f"{100 * step['median_relative_difference']:.2f} % on calibration images", flush=True)


def file_info(content: bytes) -> dict:
    """A `.tflite`'s entry in `export.json`: ops, tensors, TF's Analyzer's GPU warnings, size."""
    return {**inspect_tflite(content), "gpu_delegate": gpu_compatibility(content), "size_bytes": len(content)}


def run_qat(options: ExportOptions, model_path: str, data, train_split: str, loss: dict, out_path: str,
            report_path: str, float_groups=(), layer_forms=None) -> int:
    """Runs `banet_tf.deploy.qat` in its own process (tfmot turns tf.keras into tf_keras process-wide).

    `float_groups`: the names (`int8.FLOAT_CANDIDATES`) of what the int8
    export kept float; the QAT model keeps them float too. `layer_forms`:
    `forms.qat_forms` of int8's choice, which the QAT model takes too.
    """
    command = [*module_command("banet_tf.deploy.qat"), "--model", model_path,
               "--data", json.dumps(dataclasses.asdict(data)), "--split", train_split, "--out", out_path,
               "--report", report_path, "--loss", loss["loss"], "--variance-focus", str(loss["variance_focus"]),
               *options.qat_flags, "--calibration-samples", str(min(options.calibration_samples, 16))]
    patterns = dict(FLOAT_CANDIDATES)
    if float_groups:
        command += ["--float-layers", "|".join(f"(?:{patterns[name]})" for name in float_groups)]
    if layer_forms:
        command += ["--forms", json.dumps(layer_forms)]
    print(f"  QAT: {options.qat_steps} steps of fake-quantized fine-tuning in its own process", flush=True)
    return subprocess.call(command, env=child_environment())


def export_model(options: ExportOptions, model, model_path: str, data, train_split: str, train_index, loss: dict,
                 out: str) -> ExportResult:
    """Writes the SavedModel, each format's `.tflite` (and QAT's) and `export.json` to `out`.

    What needs no keeping (the SavedModels of other head forms than float32's) goes to a temporary folder,
    removed at the end.

    Raises:
        ExportError: a format that cannot be exported for a device, or QAT failed.
    """
    with tempfile.TemporaryDirectory(prefix="banet_export_") as scratch:
        return _Export(options, model, model_path, data, train_split, train_index, loss, out, scratch).run()


@contextlib.contextmanager
def timed_step(name: str):
    """Prints how long the export's step `name` took, once it is done: where an export's minutes go."""
    start = time.perf_counter()
    yield
    print(f"  [{time.perf_counter() - start:6.1f} s] {name}", flush=True)


class _Export:
    """One export's state between its steps: the forms, the SavedModels, the float32 content that the integer
    formats are measured against, the training images of the depth scale correction, `export.json`."""

    def __init__(self, options, model, model_path, data, train_split, train_index, loss, out, scratch):
        self.options, self.model, self.model_path, self.data = options, model, model_path, data
        self.train_split, self.train_index, self.loss, self.out, self.scratch = \
            train_split, train_index, loss, out, scratch
        self.training = training_description(data, train_split, model_path)
        self.files: dict[str, str] = {}
        self.depth_scales: dict = {}
        self.reference: list = []  # training images, their float32 depth, their ground-truth pixels
        self.float_content: bytes | None = None

    def run(self) -> ExportResult:
        left = fileio.remove_temporaries(self.out)
        if left:
            print(f"  removed {len(left)} temporary file(s) that a killed export left in {self.out}: "
                  f"{', '.join(left)}")
        folded = fold.fold_output_batchnorms(self.model)
        print(f"  output BNs, {fold.describe(folded)}")
        with timed_step(f"head forms ({self.options.head_forms})"):
            self.forms, formats = choose_export_forms(self.model, list(self.options.formats), self.options.threads,
                                                      self.options.qat, self.options.head_forms)
        with timed_step("SavedModels"):
            self.saved_models = export_saved_models(self.model, self.out, self.forms, self.scratch)
        self._print_saved_models()
        self.calibration = calibration_images(self.train_index, self.data, self.options.calibration_samples) \
            if {*INTEGER, "integer"} & set(formats) else None
        # The model beside the export (`../best.keras` in a run folder): the same report wherever the run lies.
        self.report = {"model": os.path.relpath(self.model_path, self.out),
                       "input_size": list(input_size_of(self.model)), "output_batchnorms": folded,
                       "forms": self.forms, "files": {}}
        self.integer_reports: dict[str, Int8Report] = {}  # the conversion's report of each integer format
        for fmt in (fmt for fmt in formats if fmt != "integer"):
            with timed_step(f"banet_{fmt}.tflite"):
                self._convert(fmt)
        if "integer" in formats:
            with timed_step("banet_integer.tflite"):
                self._write_integer()
        if self.options.qat:
            with timed_step("banet_qat_int8.tflite (QAT)"):
                self._write_qat()
        return self._finish()

    def _print_saved_models(self) -> None:
        others: dict[str, list[str]] = {}  # the SavedModels in scratch, and the formats converted from each
        for fmt, folder in self.saved_models.items():
            if folder != self.saved_models["float32"]:
                others.setdefault(os.path.basename(folder), []).append(fmt)
        print("  saved_model/ written" + "".join(f"; {', '.join(formats)} from a SavedModel with {choice}'s forms"
                                                 for choice, formats in others.items()))

    def _corrected(self, fmt: str, content: bytes) -> bytes:
        """`content` with its depth scale corrected against float32 on training images."""
        if not self.options.depth_scale_samples:
            return content
        if not self.reference:
            images, masks = ground_truth_pixels(self.train_index, self.data, self.options.depth_scale_samples)
            self.reference.extend([images, predictions(self.float_content, images), masks])
        content, self.depth_scales[fmt] = depth_scale.correct_depth_scale(content, *self.reference)
        print(f"  {fmt}: {depth_scale.describe(self.depth_scales[fmt])}", flush=True)
        return content

    def _write(self, fmt: str, content: bytes, float_groups=()) -> None:
        """Describes `content` in its metadata and writes it as `banet_<fmt>.tflite`."""
        factor = self.depth_scales[fmt]["factor"] if fmt in self.depth_scales else None
        self.files[fmt] = os.path.join(self.out, f"banet_{fmt}.tflite")
        content = metadata.embed(content, model_description(self.model, fmt, content, self.training, float_groups,
                                                            factor), self.files[fmt])
        fileio.write_bytes(self.files[fmt], content)
        self.report["files"][fmt] = file_info(content)

    def _convert(self, fmt: str) -> None:
        float_reference = int8_float_reference(self.saved_models, self.float_content, fmt) \
            if fmt in INTEGER else None
        content, integer = convert_with_report(self.saved_models[fmt], fmt, self.calibration, float_reference,
                                               not self.options.all_int8, self.options.int8_target)
        if fmt == "float32":
            self.float_content = content
        if integer is not None:
            self.integer_reports[fmt] = integer
            print_selection(integer, fmt)
            print(f"  {fmt}: {input_grid.describe(integer.input_grid)}", flush=True)
            print(f"  {fmt}: {output_ranges.describe(integer.own_ranges)}", flush=True)
            content = self._corrected(fmt, content)
        self._write(fmt, content, integer.float_groups if integer is not None else ())
        info = self.report["files"][fmt]
        analyzer = "no GPU-delegate warning" if info["gpu_delegate"]["compatible"] else \
            f"{len(info['gpu_delegate']['warnings'])} GPU-delegate warning(s)"
        print(f"  banet_{fmt}.tflite: {info['size_bytes'] / 1e6:.2f} MB, {info['input']['dtype']} in, "
              f"{sum(info['ops'].values())} builtin ops, {analyzer} from TF's Analyzer (not a GPU runtime)")

    def _write_integer(self) -> None:
        """`banet_integer.tflite` (`banet_tf.deploy.integer`) and its `export.json` entry."""
        result = export_integer(self.model, self.forms["integer"]["chosen"], self.scratch, self.calibration)
        self._write("integer", result.content, result.int8_groups)
        self.report["files"]["integer"].update(result.report())
        print(f"  banet_integer.tflite: {self.report['files']['integer']['size_bytes'] / 1e6:.2f} MB, "
              f"{census_line(result.census)}", flush=True)

    def _write_qat(self) -> None:
        """`banet_qat_int8.tflite`: QAT in its own process, then the same depth scale correction as int8's."""
        path = os.path.join(self.out, "banet_qat_int8.tflite")
        int8_report = self.integer_reports.get("int8")
        kept = int8_report.float_groups if int8_report is not None else ()
        code = run_qat(self.options, self.model_path, self.data, self.train_split, self.loss, path,
                       os.path.join(self.out, "qat.json"), kept, qat_forms(self.forms["int8"]["chosen"]))
        if code:
            raise ExportError(f"QAT failed (exit {code}); see its output above")
        with open(path, "rb") as f:
            content = self._corrected("qat_int8", f.read())
        self._write("qat_int8", content, kept)

    def _finish(self) -> ExportResult:
        all_int8 = None
        for fmt, integer in self.integer_reports.items():
            first = integer.take_all_int8()  # int8's, timed beside the result when something stayed float
            all_int8 = first if fmt == "int8" else all_int8
            self.report["files"][fmt].update(float_selection=integer.selection, input_grid=integer.input_grid,
                                             own_ranges=integer.own_ranges)
        for fmt, scale in self.depth_scales.items():
            self.report["files"][fmt]["depth_scale"] = scale
        with timed_step("WebGPU placement"):
            self.report["webgpu"] = gpu_placement(self.options.gpu_placement, self.out, self.files,
                                                  self.report["files"])
        fileio.write_json(os.path.join(self.out, "export.json"), self.report)
        return ExportResult(self.files, self.integer_reports.get("int8"), all_int8, self.depth_scales)
