"""A BANet `.tflite` model under the LiteRT interpreter, without TensorFlow.

numpy and `ai_edge_litert` only: this is what runs on the device. The input's
size, dtype, scale and zero point are read from the interpreter, so one class
serves the float32, float16, dynamic-range and int8 exports alike.
"""

from __future__ import annotations

import os
import time

import numpy as np

from banet_tf.errors import ModelFileError  # noqa: F401 (raised here, imported from here by callers)
from banet_tf.quiet import native_output
from banet_tf.runtime import metadata


def op_details(interpreter) -> list[dict]:
    """Every node of a LiteRT interpreter's graph, in order: `op_name`, `inputs`, `outputs` (tensor indices).

    LiteRT has no public op list; `_get_ops_details` is the interpreter's own,
    and every caller in the project goes through here.
    """
    return interpreter._get_ops_details()


def op_counts(interpreter) -> dict[str, int]:
    """How many nodes of each operator the graph has, by name."""
    counts: dict[str, int] = {}
    for op in op_details(interpreter):
        counts[op["op_name"]] = counts.get(op["op_name"], 0) + 1
    return counts


def tensor_summary(details: dict) -> dict:
    """`{"shape", "dtype", "scale", "zero_point"}` of an interpreter's input or output details."""
    scale, zero_point = details["quantization"]
    return {"shape": [int(d) for d in details["shape"]], "dtype": np.dtype(details["dtype"]).name,
            "scale": float(scale), "zero_point": int(zero_point)}


def interpreter_of(threads: int | None = None, **model) -> object:
    """A LiteRT interpreter of `model_path=` or `model_content=`, its XNNPACK start-up notice kept quiet."""
    from ai_edge_litert.interpreter import Interpreter

    with native_output():
        return Interpreter(**model, num_threads=threads)


def invoke_times_ms(interpreter, runs: int, warmup: int = 2) -> list[float]:
    """`runs` timings in ms of the interpreter's `invoke` on the inputs already set, after `warmup` untimed calls."""
    for _ in range(warmup):
        interpreter.invoke()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        interpreter.invoke()
        times.append(1000.0 * (time.perf_counter() - start))
    return times


_INTEGER_INPUTS = (np.uint8, np.int8)


class DepthModel:
    """One `.tflite` depth estimator: (1, H, W, 3) RGB in [0, 255] to (1, H, W, 1) metres.

    Args:
        path: The `.tflite` file.
        threads: CPU threads of the interpreter (XNNPACK).

    Attributes:
        description: The model's `banet_tf` metadata (`banet_tf.runtime.metadata`),
            or None for a model converted elsewhere.

    Raises:
        ModelFileError: naming the file, when it is missing, corrupt, or its
            input is not one RGB image tensor of static size.
    """

    def __init__(self, path: str, threads: int = 2):
        if not os.path.isfile(path):
            raise ModelFileError(f"model file not found: {path}")
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be an int >= 1. Received: threads={threads!r}")
        try:
            self.interpreter = interpreter_of(threads, model_path=path)
            with native_output():
                self.interpreter.allocate_tensors()
        except (ValueError, RuntimeError) as error:
            raise ModelFileError(f"{path} is not a loadable .tflite model: {error}") from error
        self.path, self.threads = path, threads
        with open(path, "rb") as f:
            self.description = metadata.read(f.read(), path)
        inputs, outputs = self.interpreter.get_input_details(), self.interpreter.get_output_details()
        if len(inputs) != 1 or len(outputs) != 1:
            raise ModelFileError(
                f"{path}: expected one input image and one depth output; the model has {len(inputs)} input(s) "
                f"and {len(outputs)} output(s)")
        self._input, self._output = inputs[0], outputs[0]
        shape = tuple(int(d) for d in self._input["shape"])
        signature = tuple(int(d) for d in self._input.get("shape_signature", self._input["shape"]))
        dtype = np.dtype(self._input["dtype"])
        if len(shape) != 4 or shape[0] != 1 or shape[3] != 3 or -1 in signature:
            raise ModelFileError(
                f"{path}: the input is not one RGB image tensor of static size (1, H, W, 3); "
                f"it is {signature} of {dtype.name}")
        if dtype not in (np.float32, *_INTEGER_INPUTS):
            raise ModelFileError(f"{path}: unsupported input dtype {dtype.name} (float32, uint8 or int8 expected)")
        self.input_size = (shape[1], shape[2])
        self.input_dtype = dtype
        self.input_scale, self.input_zero_point = self._input["quantization"]
        self.output_scale, self.output_zero_point = self._output["quantization"]

    @property
    def training_focal_px(self) -> float | None:
        """The training camera's focal length in input pixels, from the metadata (None if not recorded)."""
        focal = ((self.description or {}).get("training") or {}).get("focal_px")
        return float(focal) if isinstance(focal, int | float) and not isinstance(focal, bool) and focal > 0 else None

    def require_training_focal_px(self) -> float:
        """`training_focal_px`, or a ModelFileError saying the depth cannot be rescaled for another camera."""
        focal = self.training_focal_px
        if focal is None:
            raise ModelFileError(f"{self.path} does not record the focal length of its training camera, so its depth "
                                 "cannot be rescaled for another camera: leave out --focal-px/--intrinsics")
        return focal

    def _quantized_input(self, image: np.ndarray) -> np.ndarray:
        if self.input_dtype == np.float32:
            return image.astype(np.float32)
        scale, zero_point = self.input_scale or 1.0, self.input_zero_point
        info = np.iinfo(self.input_dtype)
        return np.clip(np.round(image / scale + zero_point), info.min, info.max).astype(self.input_dtype)

    def predict(self, network_input: np.ndarray) -> np.ndarray:
        """Depth in metres, (H, W) float32, of one (H, W, 3) RGB input in [0, 255] at the model's size."""
        network_input = np.asarray(network_input)
        if network_input.shape != (*self.input_size, 3):
            raise ValueError(
                f"{self.path} takes ({self.input_size[0]}, {self.input_size[1]}, 3) inputs. "
                f"Received: shape={network_input.shape}")
        self.interpreter.set_tensor(self._input["index"], self._quantized_input(network_input)[None])
        self.interpreter.invoke()
        out = self.interpreter.get_tensor(self._output["index"])
        if np.dtype(out.dtype) != np.float32:
            out = (out.astype(np.float32) - self.output_zero_point) * self.output_scale
        return out.reshape(self.input_size).astype(np.float32)

    def benchmark(self, runs: int = 20, warmup: int = 2) -> dict:
        """Latency of `invoke` alone on a fixed input: median and p90 in ms over `runs`."""
        if runs < 1:
            raise ValueError(f"runs must be >= 1. Received: runs={runs!r}")
        image = np.random.default_rng(0).uniform(0, 255, (*self.input_size, 3))
        self.interpreter.set_tensor(self._input["index"], self._quantized_input(image)[None])
        times = invoke_times_ms(self.interpreter, runs, warmup)
        return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)), "runs": runs,
                "threads": self.threads}

    def op_names(self) -> list[str]:
        """The operator of every node, in order (builtin names, or the custom code of a custom op)."""
        return [op["op_name"] for op in op_details(self.interpreter)]
