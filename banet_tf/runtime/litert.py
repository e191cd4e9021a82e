"""A BANet `.tflite` model under LiteRT, without TensorFlow.

numpy and `ai_edge_litert` only: this is what runs on the device. The input's
size, dtype, scale and zero point are read from the interpreter, so one class
serves the float32, float16, dynamic-range and int8 exports alike.

Two engines run it. The default is the LiteRT interpreter with XNNPACK, which
also gives the per-op view that the export's inspection and profiling use.
With an `accelerator` (`ACCELERATORS`), LiteRT's `CompiledModel` runs it on
that accelerator, with the CPU taking whatever the accelerator cannot: no
GPU or NPU present means everything on the CPU, which the model says
(`DepthModel.engine`). On the CPU both engines give the same outputs, bit
for bit, in the same time (docs/deployment.md, "Accelerators", has the figures).
"""

from __future__ import annotations

import atexit
import gc
import os
import platform
import re
import time
import weakref

import numpy as np
from ai_edge_litert.compiled_model import CompiledModel
from ai_edge_litert.cpu_options import CpuOptions
from ai_edge_litert.hardware_accelerator import HardwareAccelerator
from ai_edge_litert.interpreter import Interpreter, OpResolverType
from ai_edge_litert.options import Options

from banet_tf.errors import ModelFileError  # noqa: F401 (raised here, imported from here by callers)
from banet_tf.internals import litert_ops
from banet_tf.quiet import captured_native_output, flush_all, native_output, verbose
from banet_tf.runtime import metadata


def op_details(interpreter) -> list[dict]:
    """Every node of a LiteRT interpreter's graph, in order: `op_name`, `inputs`, `outputs` (tensor indices).

    LiteRT has no public op list (`banet_tf.internals.litert_ops`); every caller in the project goes through here.
    """
    return litert_ops(interpreter)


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


def interpreter_of(threads: int | None = None, kernels: str = "xnnpack", **model) -> object:
    """A LiteRT interpreter of `model_path=` or `model_content=`, its XNNPACK start-up notice kept quiet.

    `kernels` (`KERNELS`): "xnnpack", LiteRT's default CPU delegate; "builtin", LiteRT's own kernels
    without it (`BUILTIN_WITHOUT_DEFAULT_DELEGATES`), what a device runtime built without XNNPACK, other
    delegates and an NPU's CPU fallback run.
    """
    if kernels not in KERNELS:
        raise ValueError(f"Unknown kernels {kernels!r}. Valid kernels: {', '.join(KERNELS)}.")
    resolver = OpResolverType.AUTO if kernels == "xnnpack" else OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES
    with native_output():
        return Interpreter(**model, num_threads=threads, experimental_op_resolver_type=resolver)


def invoke_times_ms(interpreter, runs: int, warmup: int = 2) -> list[float]:
    """`runs` timings in ms of the interpreter's `invoke` on the inputs already set, after `warmup` untimed calls."""
    return call_times_ms(interpreter.invoke, runs, warmup)


def call_times_ms(call, runs: int, warmup: int = 2) -> list[float]:
    """`runs` timings in ms of `call()`, after `warmup` untimed calls."""
    for _ in range(warmup):
        call()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        call()
        times.append(1000.0 * (time.perf_counter() - start))
    return times


def interleaved_times_ms(calls, rounds: int, warmup: int = 20) -> list[list[float]]:
    """Timings in ms of several calls in turn, one of each per round, after `warmup` of each.

    The rounds run the calls in order and in reverse by turns (AB BA, or
    ABC CBA), so that none always follows the same one. All of a round run
    within a few invocations of each other, so a busy neighbour weighs on all
    alike, where blocks of runs of one and then of the next let it fall on
    one only: on a shared host, the ratio of two calls' times within a round
    holds where their medians over separate blocks moved by up to 1.8x.
    """
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1. Received: rounds={rounds!r}")
    for call in calls:
        for _ in range(warmup):
            call()
    times: list[list[float]] = [[] for _ in calls]
    order = list(range(len(calls)))
    for round_ in range(rounds):
        for i in (order if round_ % 2 == 0 else order[::-1]):
            start = time.perf_counter()
            calls[i]()
            times[i].append(1000.0 * (time.perf_counter() - start))
    return times


def paired_times_ms(first, second, pairs: int, warmup: int = 20) -> tuple[list[float], list[float]]:
    """Timings in ms of two calls in turn, one of each per pair (AB, then BA): `interleaved_times_ms` of two."""
    first_times, second_times = interleaved_times_ms((first, second), pairs, warmup)
    return first_times, second_times


def cpu_description(cpuinfo: str = "/proc/cpuinfo") -> dict:
    """The CPU this runs on, as a latency figure must name it: its model name and whether int8 has dot products.

    `int8_dot_product` is the instruction set that makes int8 GEMMs fast
    (x86's AVX-512 VNNI or AVX-VNNI, Arm's dotprod), or None where int8
    GEMMs are no faster than float32 ones (x86 with AVX2 alone).
    """
    name, flags = None, set()
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = (part.strip() for part in line.partition(":"))
                if key == "model name" and name is None:
                    name = value
                elif key in ("flags", "Features"):  # x86, Arm
                    flags |= set(value.split())
    except OSError:  # not Linux: the name alone
        pass
    name = name or platform.processor() or platform.machine()
    dot = next((flag for flag in ("avx512_vnni", "avx_vnni", "asimddp") if flag in flags), None)
    return {"name": name, "int8_dot_product": dot, "cpus": os.cpu_count()}


_INTEGER_INPUTS = (np.uint8, np.int8)
ACCELERATORS = ("cpu", "gpu", "npu")
KERNELS = ("xnnpack", "builtin")
# What LiteRT logs when an accelerator is missing: the reason a run gives for running on the CPU instead.
_ABSENT = {
    "gpu": re.compile(r"(Failed to initialize WebGPU environment: .*|Couldn't load Vulkan: .*)$"),
    "npu": re.compile(r"(NPU accelerator could not be loaded.*|No compiler plugin found.*)$"),
}
_OPEN: weakref.WeakSet = weakref.WeakSet()
_started = False  # once a CompiledRunner has been made, LiteRT's shared environment lives to the process's end


class CompiledRunner:
    """One `.tflite` under LiteRT's `CompiledModel` on `accelerator`, the CPU taking what it cannot.

    Attributes:
        engine: What runs the model, in words, for the run's start-up line:
            the accelerator, or the CPU and why.
    """

    def __init__(self, content: bytes, accelerator: str, threads: int):
        if accelerator not in ACCELERATORS:
            raise ValueError(f"Unknown accelerator {accelerator!r}. Valid accelerators: {', '.join(ACCELERATORS)}.")
        global _started
        self._model, self._log = None, []
        self._content = content  # the model's bytes, which LiteRT reads from, live as long as it does
        # LiteRT logs the set-up of the environments it makes: for the compile, the buffers, and the first run.
        with captured_native_output():
            self._start(accelerator, threads)
            self.run(np.zeros(self._input_shape, self._input_dtype))  # a warm-up run, out of sight
            gc.collect()  # a failed attempt's environment, held by its traceback, is let go (and logs it) here
        _OPEN.add(self)
        _started = True

    def _start(self, accelerator: str, threads: int) -> None:
        if accelerator == "cpu":
            self._compile("cpu", threads)
            self.engine = "LiteRT's CompiledModel on the CPU (XNNPACK)"
        else:
            name = accelerator.upper()
            try:
                self._compile(accelerator, threads)
                reason = _absence(self._log, accelerator)
            except RuntimeError as error:
                reason = _absence(self._log, accelerator) or " ".join(str(error).split())
                self._compile("cpu", threads)
                self.engine = f"the CPU: no usable {name} here ({reason})"
            else:
                if reason is not None:
                    self.engine = f"the CPU: no {name} here ({reason})"
                else:
                    some = "" if self._model.is_fully_accelerated() else ", the ops it cannot run on the CPU"
                    self.engine = f"LiteRT's CompiledModel on the {name}{some}"
        signature = self._model.get_signature_list()
        key = next(iter(signature))
        self._inputs = self._model.create_input_buffers(0)
        self._outputs = self._model.create_output_buffers(0)
        model_input = self._model.get_input_tensor_details(key)[signature[key]["inputs"][0]]
        self._input_shape, self._input_dtype = tuple(model_input["shape"]), np.dtype(model_input["dtype"])
        output = self._model.get_output_tensor_details(key)[signature[key]["outputs"][0]]
        self._output_size = int(np.prod(output["shape"]))
        self._output_dtype = np.dtype(output["dtype"])

    def _compile(self, accelerator: str, threads: int) -> None:
        """Compiles for `accelerator` (with the CPU beside it); LiteRT's log goes to `_log`, not the screen."""
        with captured_native_output() as log:
            try:
                flags = HardwareAccelerator.CPU
                if accelerator != "cpu":
                    flags |= getattr(HardwareAccelerator, accelerator.upper())
                options = Options(hardware_accelerators=flags, cpu_options=CpuOptions(num_threads=threads))
                self._model = CompiledModel.from_buffer(self._content, options=options)
            finally:
                self._log = log

    def run(self, network_input: np.ndarray) -> np.ndarray:
        """The output tensor, flat, of one batch-of-one input already in the model's dtype."""
        self._inputs[0].write(np.ascontiguousarray(network_input))
        self._model.run_by_index(0, self._inputs, self._outputs)
        return self._outputs[0].read(self._output_size, self._output_dtype)

    def close(self) -> None:
        """Releases the compiled model and its LiteRT environment, whose farewell log stays off the screen."""
        if self._model is None:
            return
        with captured_native_output():
            self._model = self._inputs = self._outputs = None
            gc.collect()


def _absence(log: list[str], accelerator: str) -> str | None:
    """The line of LiteRT's log that says `accelerator` is absent, or None."""
    for line in reversed(log):
        found = _ABSENT[accelerator].search(line.strip())
        if found:
            return found.group(1)
    return None


@atexit.register
def _close_open_runners() -> None:
    """Closes what is still open, quietly; LiteRT's shared environment says goodbye on stderr after Python's
    last word, so once a `CompiledModel` has run, stderr is shut first (BANET_VERBOSE=1 keeps it)."""
    for runner in list(_OPEN):
        runner.close()
    if _started and not verbose():
        flush_all()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)


class DepthModel:
    """One `.tflite` depth estimator: (1, H, W, 3) RGB in [0, 255] to (1, H, W, 1) metres.

    Args:
        path: The `.tflite` file.
        threads: CPU threads of the interpreter (XNNPACK).
        accelerator: None for the LiteRT interpreter (XNNPACK); `"cpu"`,
            `"gpu"` or `"npu"` for LiteRT's `CompiledModel` on that
            accelerator, the CPU running what it cannot (`CompiledRunner`).

    Attributes:
        description: The model's `banet_tf` metadata (`banet_tf.runtime.metadata`),
            or None for a model converted elsewhere.
        digest_holds: True when the file matches the digest its export
            recorded; False for a model converted elsewhere, which has none.
        engine: What runs the model, in words (the interpreter, or
            `CompiledRunner.engine`).

    Raises:
        ModelFileError: naming the file, when it is missing, corrupt, does not
            match the digest its export recorded, or its input is not one RGB
            image tensor of static size.
    """

    def __init__(self, path: str, threads: int = 2, accelerator: str | None = None, kernels: str = "xnnpack"):
        if not os.path.isfile(path):
            raise ModelFileError(f"model file not found: {path}")
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be an int >= 1. Received: threads={threads!r}")
        if kernels != "xnnpack" and accelerator is not None:
            raise ValueError(f"kernels={kernels!r} is for the interpreter; a CompiledModel ({accelerator}) picks "
                             "its own")
        with open(path, "rb") as f:
            content = f.read()
        # The digest is checked before LiteRT sees the bytes, and LiteRT is given these bytes, not the path.
        self.description, self.digest_holds = metadata.verified(content, path)
        try:
            self.interpreter = interpreter_of(threads, kernels, model_content=content)
            with native_output():
                self.interpreter.allocate_tensors()
        except (ValueError, RuntimeError) as error:
            raise ModelFileError(f"{path} is not a loadable .tflite model: {error}") from error
        self.path, self.threads = path, threads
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
        self._compiled = None
        self.engine = "the LiteRT interpreter on the CPU (" + \
            ("XNNPACK" if kernels == "xnnpack" else "LiteRT's builtin kernels, without XNNPACK") + ")"
        if accelerator is not None:
            try:
                self._compiled = CompiledRunner(content, accelerator, threads)
            except RuntimeError as error:
                raise ModelFileError(f"{path}: LiteRT's CompiledModel cannot run it: "
                                     f"{' '.join(str(error).split())}") from error
            self.engine = self._compiled.engine

    def close(self) -> None:
        """Releases the `CompiledModel`, if one runs the model (the interpreter needs nothing)."""
        if self._compiled is not None:
            self._compiled.close()

    def __enter__(self) -> DepthModel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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
        network_input = self._quantized_input(network_input)[None]
        if self._compiled is not None:
            out = self._compiled.run(network_input)
        else:
            self.interpreter.set_tensor(self._input["index"], network_input)
            self.interpreter.invoke()
            out = self.interpreter.get_tensor(self._output["index"])
        if np.dtype(out.dtype) != np.float32:
            out = (out.astype(np.float32) - self.output_zero_point) * self.output_scale
        return out.reshape(self.input_size).astype(np.float32)

    def benchmark(self, runs: int = 20, warmup: int = 2) -> dict:
        """Latency of `invoke` alone on a fixed input: median and p90 in ms over `runs`."""
        if runs < 1:
            raise ValueError(f"runs must be >= 1. Received: runs={runs!r}")
        times = call_times_ms(self.timed_call(), runs, warmup)
        return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)), "runs": runs,
                "threads": self.threads}

    def timed_call(self):
        """What `benchmark` times: a call that runs the model on a fixed input (`invoke` alone)."""
        image = self._quantized_input(np.random.default_rng(0).uniform(0, 255, (*self.input_size, 3)))[None]
        if self._compiled is not None:
            return lambda: self._compiled.run(image)
        self.interpreter.set_tensor(self._input["index"], image)
        return self.interpreter.invoke

    def op_names(self) -> list[str]:
        """The operator of every node, in order (builtin names, or the custom code of a custom op)."""
        return [op["op_name"] for op in op_details(self.interpreter)]
