"""The native start-up notices of TensorFlow, its converter and LiteRT, kept off the terminal.

TensorFlow 2.21 writes its C++ start-up lines (oneDNN, CUDA, CPU features,
absl's "before absl::InitializeLog()" warning) straight to file descriptor 2,
before absl logging is set up, where `TF_CPP_MIN_LOG_LEVEL` no longer reaches
them. The TFLite converter prints its calibration settings
(`fully_quantize: 0, ...`) from C++, and LiteRT announces its XNNPACK delegate.
`native_output()` captures file descriptors 1 and 2 around such a call and
writes back every line that is not one of these known notices, so real
warnings and errors still show (after the call). `install()`, run when
`banet_tf` is imported, does so around the first `import tensorflow`; the
LiteRT runtime never imports TensorFlow, so it costs it nothing.

`BANET_VERBOSE=1` in the environment turns the filter off. Standard library
only: the runtime imports this module on a device without TensorFlow.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.abc
import importlib.machinery
import os
import re
import sys
import tempfile
import warnings

VERBOSE_ENV = "BANET_VERBOSE"

# One pattern per known notice; anything else is written back.
NOTICES = re.compile("|".join((
    r"^WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR$",
    r"^I\d{4} [\d:.]+ +\d+ \S+\] ",  # absl INFO lines (oneDNN, cudart_stub, cpu_feature_guard, ...)
    r"^To enable the following instructions: .* in other operations, rebuild TensorFlow",  # cpu_feature_guard
    r"^E\d{4} [\d:.]+ +\d+ cuda_platform\.cc:\d+\] failed call to cuInit: .*\(303\)$",  # no NVIDIA driver
    r"^E\d{4} [\d:.]+ +\d+ node_def_util\.cc:\d+\] NodeDef mentions attribute Truncate ",  # converter, benign
    r"^fully_quantize: \d, inference_type: \d+, input_inference_type: \w+, output_inference_type: \w+$",
    r"^INFO: Created TensorFlow Lite XNNPACK delegate for CPU\.$",
)))


def verbose() -> bool:
    return os.environ.get(VERBOSE_ENV, "") not in ("", "0")


def flush_all() -> None:
    """Flushes Python's and C's standard streams: LiteRT logs through C's buffered stdout."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def _captured_fds():
    """Points fds 1 and 2 at temporary files inside; yields `{fd: text}`, filled when the block exits."""
    flush_all()
    saved, files, texts = {}, {}, {}
    try:
        for fd in (1, 2):
            files[fd] = tempfile.TemporaryFile()
            saved[fd] = os.dup(fd)
            os.dup2(files[fd].fileno(), fd)
        yield texts
    finally:
        flush_all()
        for fd, original in saved.items():
            os.dup2(original, fd)
            os.close(original)
        for fd, file in files.items():
            file.seek(0)
            texts[fd] = file.read().decode("utf-8", "replace")
            file.close()


@contextlib.contextmanager
def native_output():
    """Captures what C++ (and Python) write to fds 1 and 2 inside, and writes back all but the notices."""
    if verbose():
        yield
        return
    texts: dict[int, str] = {}
    try:
        with _captured_fds() as texts:
            yield
    finally:  # on an exception too: what was captured may say why
        for fd, text in texts.items():
            kept = [line for line in text.splitlines(keepends=True) if not NOTICES.search(line.rstrip("\n"))]
            if kept:
                os.write(fd, "".join(kept).encode())


@contextlib.contextmanager
def captured_native_output():
    """Yields a list that receives the lines written to fds 1 and 2 inside, which are not shown
    (with BANET_VERBOSE=1 they are shown as well)."""
    lines: list[str] = []
    texts: dict[int, str] = {}
    try:
        with _captured_fds() as texts:
            yield lines
    finally:  # on an exception too: the lines say why
        for fd, text in texts.items():
            lines.extend(text.splitlines())
            if verbose() and text:
                os.write(fd, text.encode())


@contextlib.contextmanager
def deprecated_interpreter_warning():
    """TensorFlow's QuantizationDebugger builds a `tf.lite.Interpreter` itself, which warns that it is
    deprecated in favour of `ai_edge_litert`; the debugger has no LiteRT form yet, so that warning is
    silenced where the debugger runs, and nowhere else."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"\s*Warning: tf\.lite\.Interpreter is deprecated",
                                category=UserWarning)
        yield


class _QuietTensorFlow(importlib.abc.MetaPathFinder):
    """Finds `tensorflow` as usual and runs its first import inside `native_output()`."""

    def find_spec(self, name, path=None, target=None):
        if name != "tensorflow":
            return None
        sys.meta_path.remove(self)  # once, and not for the search below
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        with native_output():
            self._loader.exec_module(module)
            # The device platforms start on the first op, and CUDA's start says "failed call to cuInit"
            # on a machine without a driver: listing the physical devices starts them here, in the capture.
            # (The logical devices, whose settings must come first, are not initialised by this.)
            module.config.list_physical_devices()

    def __getattr__(self, name):  # everything else (get_resource_reader, is_package, ...) as the real loader
        return getattr(self._loader, name)


def install() -> None:
    """Quiets TensorFlow's first import, unless it already happened or `BANET_VERBOSE` is set."""
    if verbose() or "tensorflow" in sys.modules or any(isinstance(f, _QuietTensorFlow) for f in sys.meta_path):
        return
    # TensorFlow's C++ warnings (the converter's "Ignored output_format", ...) too, as `./dev` does: the
    # installed commands run without it.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.meta_path.insert(0, _QuietTensorFlow())
