"""SavedModel and TFLite export of a trained BANet model.

Every `.tflite` is converted with TFLite's builtin ops only (no Flex/select-TF
ops, which a device runtime does not have) at a static batch of 1 and the
model's fixed input size. A model that would need either fails here, loudly,
rather than on the device.

Formats:

- `float32`: the reference conversion.
- `float16`: float16 weights, float32 compute (half the size; GPU delegates
  run it natively).
- `dynamic`: int8 weights, activations quantized on the fly.
- `int8`: full-integer, calibrated on images of the run's own data pipeline.
  The input is uint8 RGB (the model takes [0, 255], so a camera frame goes in
  as it is, scale 1, zero point 0, whatever range the calibration images
  happen to span). The final sigmoid and the scaling to metres stay in
  float32, so the depth is not limited to the 256 levels of an int8 tensor
  (0.31 m steps over 80 m).

int8 and the float model's accuracy: `banet_tf.deploy.int8`.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import shutil
import tempfile

import keras
import tensorflow as tf

import banet_tf
from banet_tf import internals
from banet_tf.deploy.conversion import converted, make_converter
from banet_tf.deploy.forms import apply_forms, differ
from banet_tf.deploy.int8 import INT8_TARGET, Int8Report, convert_int8
from banet_tf.errors import BanetError
from banet_tf.models.names import INT8_FLOAT_LAYERS
from banet_tf.runtime.litert import interpreter_of, op_counts, tensor_summary

FORMATS = ("float32", "float16", "dynamic", "int8", "int8_gpu", "integer")
# The integer formats, calibrated and converted by `int8.convert_int8`: `int8_gpu` is int8 with the head
# forms a GPU delegate runs whole (`forms.for_gpu`), where int8's own leave some of its ops to the CPU.
# `integer` (no float op at all, for an NPU) is converted by `banet_tf.deploy.integer` instead.
INTEGER = ("int8", "int8_gpu")


class ExportError(BanetError, RuntimeError):
    """A model that cannot be exported for a device as asked (Flex ops, dynamic shapes, ...)."""


def input_size_of(model) -> tuple[int, int]:
    shape = tuple(model.input.shape)
    if len(shape) != 4 or shape[1] is None or shape[2] is None or shape[3] != 3:
        raise ExportError(f"{model.name}: expected an (N, H, W, 3) image input of fixed size; got {shape}")
    return int(shape[1]), int(shape[2])


def export_saved_model(model, path: str) -> str:
    """Writes a SavedModel with one `serving_default` signature of static shape (1, H, W, 3) float32.

    Written to a temporary folder and renamed into place, so `path` is either
    the complete export or absent.
    """
    h, w = input_size_of(model)
    # The variables in the model's own order: the archive's own is that of their capture, which changes
    # from process to process, and the bytes of the SavedModel with it.
    archive = internals.keras_ordered_export_archive(keras.export.ExportArchive, model)
    archive.track(model)
    archive.add_endpoint(
        name="serving_default",
        fn=lambda images: {"depth": model(images, training=False)},
        input_signature=[tf.TensorSpec((1, h, w, 3), tf.float32, name="images")],
    )
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".saved_model.", dir=parent)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            archive.write_out(tmp)
        _content_uuid(os.path.join(tmp, "fingerprint.pb"))
        if os.path.exists(path):
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
    return path


def _content_uuid(fingerprint_path: str) -> None:
    """Gives a SavedModel's fingerprint a UUID drawn from its content hashes, where TensorFlow draws one at random
    on every save: the same model then writes the same bytes. (The UUID names a save; the hashes beside it,
    which TensorFlow computes from the graph, the signatures, the objects and the checkpoint, stay as they are.)
    """
    from tensorflow.core.protobuf import fingerprint_pb2

    fingerprint = fingerprint_pb2.FingerprintDef()
    with open(fingerprint_path, "rb") as f:
        fingerprint.ParseFromString(f.read())
    fingerprint.uuid = ""
    hashes = fingerprint.SerializeToString(deterministic=True)
    fingerprint.uuid = str(int.from_bytes(hashlib.sha256(hashes).digest()[:16], "big"))
    with open(fingerprint_path, "wb") as f:
        f.write(fingerprint.SerializeToString(deterministic=True))


def export_saved_models(model, out: str, forms: dict, scratch: str) -> dict[str, str]:
    """The SavedModel to convert each format from, `{format: folder}`, each with its choice's head forms.

    `forms` is `{choice: {"formats": [...], "chosen": a deploy.forms.choose_forms
    report}}` (choices: `float32`, `int8`, `int8_gpu`), float32 always among
    them. `<out>/saved_model/` is the model with float32's forms: the
    SavedModel a TensorFlow user serves, and the float32 and float16 files'
    source. Each other choice whose forms differ from those of every
    SavedModel written before gets its own in `scratch/<choice>`; where they
    agree, its formats come from that one. The model keeps the forms of the
    last one written.
    """
    apply_forms(model, forms["float32"]["chosen"])
    float_model = export_saved_model(model, os.path.join(out, "saved_model"))
    folders = dict.fromkeys(forms["float32"]["formats"], float_model)
    written = [(forms["float32"]["chosen"], float_model)]
    for choice, entry in forms.items():
        if choice == "float32" or not entry["formats"]:
            continue
        folder = next((folder for chosen, folder in written if not differ(chosen, entry["chosen"])), None)
        if folder is None:
            apply_forms(model, entry["chosen"])
            folder = export_saved_model(model, os.path.join(scratch, choice))
            written.append((entry["chosen"], folder))
        folders.update(dict.fromkeys(entry["formats"], folder))
    return folders


def int8_float_reference(saved_models: dict[str, str], float_content: bytes, fmt: str = "int8") -> bytes:
    """The float32 `.tflite` that an integer format's conversion takes as `float_content`.

    The float-layer selection names the tensors that stay float by the
    float32 model's op names, so it needs a float32 file of `fmt`'s forms:
    `float_content` (the float32 file) where `fmt` converts from the same
    SavedModel, else one converted from `fmt`'s own.
    """
    if saved_models[fmt] != saved_models["float32"]:
        return convert(saved_models[fmt], "float32")
    return float_content


def convert(saved_model_dir: str, fmt: str, representative_images=None, float_content: bytes | None = None,
            select: bool = True, target: float = INT8_TARGET) -> bytes:
    """`convert_with_report`'s file alone."""
    return convert_with_report(saved_model_dir, fmt, representative_images, float_content, select, target)[0]


def convert_with_report(saved_model_dir: str, fmt: str, representative_images=None,
                        float_content: bytes | None = None, select: bool = True,
                        target: float = INT8_TARGET) -> tuple[bytes, Int8Report | None]:
    """One `.tflite` of the SavedModel, builtin ops only, and for `INTEGER` formats what their conversion did
    (`int8.Int8Report`; None for the others).

    Args:
        saved_model_dir: From `export_saved_model`.
        fmt: One of `FORMATS`.
        representative_images: For `INTEGER` formats: a callable returning an iterable
            of (1, H, W, 3) float32 images in [0, 255].
        float_content: For `INTEGER` formats: the float32 `.tflite`, which names the
            tensors that stay float and is the reference of `select_float`.
        select: For `INTEGER` formats: keep float what `select_float` finds the model
            needs (False: everything int8 but the float tail).
        target: For `INTEGER` formats: the median relative difference from the float32
            depth that `select_float` aims at.
    """
    if fmt not in FORMATS:
        raise ValueError(f"Unknown format {fmt!r}. Valid formats: {', '.join(FORMATS)}.")
    if fmt in INTEGER and (representative_images is None or float_content is None):
        raise ValueError(f"{fmt} needs representative_images for calibration and the float32 model")
    report = None
    try:
        if fmt in INTEGER:
            content, report = convert_int8(make_converter(saved_model_dir, "int8", representative_images),
                                           representative_images, float_content, select, target)
        else:
            content = converted(make_converter(saved_model_dir, fmt))
    except Exception as error:  # the converter raises ConverterError and plain exceptions alike
        raise ExportError(f"{fmt} conversion failed with builtin ops only: {error}") from error
    return check_deployable(content, fmt), report


def check_deployable(content: bytes, fmt: str) -> bytes:
    """`content` itself if a device runtime can run it; `ExportError` if it needs Flex ops or has dynamic shapes."""
    report = inspect_tflite(content)
    if report["flex_ops"]:
        raise ExportError(f"the {fmt} model needs Flex (select TF) ops {report['flex_ops']}: not deployable")
    if report["dynamic_tensors"]:
        raise ExportError(f"the {fmt} model has dynamic dimensions in {report['dynamic_tensors'][:5]}")
    return content


def inspect_tflite(content: bytes) -> dict:
    """Ops by count, Flex ops, tensors with a dynamic dimension, and the input/output types."""
    interpreter = interpreter_of(model_content=content)
    ops = op_counts(interpreter)
    dynamic = [t["name"] for t in interpreter.get_tensor_details()
               if -1 in tuple(t.get("shape_signature", t["shape"]))]
    return {
        "ops": dict(sorted(ops.items())),
        "flex_ops": sorted(name for name in ops if name.startswith("Flex")),
        "dynamic_tensors": dynamic,
        "input": tensor_summary(interpreter.get_input_details()[0]),
        "output": tensor_summary(interpreter.get_output_details()[0]),
    }


def model_description(model, fmt: str, content: bytes, training: dict, float_groups=(),
                      depth_scale: float | None = None) -> dict:
    """What a `.tflite` says of itself (`banet_tf.runtime.metadata`): model, input, output, training, float layers.

    Args:
        model: The `BanetDepthEstimator` it was converted from.
        fmt: Its format (`FORMATS`, or `"qat_int8"`).
        content: The `.tflite` itself (its input's dtype, scale and zero point are read from it).
        training: `{"dataset", "split", "focal_px", ...}` of the data the model was trained on.
        float_groups: For int8: the layer groups the float-layer selection kept float; for integer: the
            groups whose activations are int8 (the others are int16).
        depth_scale: For int8: the factor its depth was multiplied by to match the float32 depth
            (`banet_tf.deploy.depth_scale`), so that its largest depth is `max_depth` times it.
    """
    info = inspect_tflite(content)
    if fmt in (*INTEGER, "qat_int8"):
        float_layers = {"always": list(INT8_FLOAT_LAYERS), "selected": list(float_groups)}
    elif fmt == "integer":
        float_layers = {"float": [], "int8_activations": list(float_groups),
                        "int16_activations": "the other layers: the preprocessing and the tail at least"}
    elif fmt == "dynamic":
        float_layers = {"activations": "all (int8 weights, float activations)"}
    else:
        float_layers = {"all": fmt}
    return {
        "version": banet_tf.__version__,
        "format": fmt,
        "variant": model.variant,
        "backbone": model.backbone_name,
        "input": {"size": list(input_size_of(model)), "layout": "NHWC", "channels": "RGB", "range": [0, 255],
                  "dtype": info["input"]["dtype"], "scale": info["input"]["scale"],
                  "zero_point": info["input"]["zero_point"]},
        "output": {"units": "m", "max_depth": float(model.max_depth_m), "dtype": info["output"]["dtype"],
                   **({} if depth_scale is None else {"depth_scale": float(depth_scale)})},
        "training": dict(training),
        "float_layers": float_layers,
    }


def gpu_compatibility(content: bytes) -> dict:
    """What `tf.lite.experimental.Analyzer` says of the model under the GPU delegate."""
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        tf.lite.experimental.Analyzer.analyze(model_content=content, gpu_compatibility=True)
    text = buffer.getvalue()
    warnings = [line.strip() for line in text.splitlines() if "GPU COMPATIBILITY WARNING" in line
                or "Not supported op" in line]
    compatible = "Your model looks compatible with GPU delegate" in text
    return {"compatible": compatible, "warnings": warnings}
