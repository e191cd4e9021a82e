"""What the content digest check costs beside loading the model, on the largest export (DenseNet161 float32).

    python benchmarks/digest.py                          # BANet-full, densenet161, 192x608, float32
    python benchmarks/digest.py --model runs/x/export/banet_float32.tflite

Builds the model with random weights (the file's size, the only thing the
check's time depends on, is that of a trained one), converts it to float32
with the project's export code and embeds its metadata, as the export does.
Then, `--runs` times each, in turn: reading the file, the digest check
alone (`metadata.verified`), the interpreter's load of the bytes
(`Interpreter` and `allocate_tensors`), which `DepthModel` runs after the
check, and the first invocation (where XNNPACK packs the weights): the
time from a file on disk to its first depth. Prints the medians and the
check's share of that time, and writes them as JSON with the CPU.
A benchmark, not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf import fileio  # noqa: E402
from banet_tf.errors import run  # noqa: E402
from banet_tf.runtime import metadata  # noqa: E402
from banet_tf.runtime.litert import cpu_description, interpreter_of  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", help="an exported .tflite to time (default: build BANet-full densenet161 float32)")
    parser.add_argument("--runs", type=int, default=10, help="timed rounds (default 10)")
    parser.add_argument("--out", default=os.path.join("runs", "bench", "digest.json"),
                        help="JSON result (default runs/bench/digest.json)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"--runs must be >= 1, got {args.runs}")
    return args


def build_densenet161(folder: str) -> str:
    """BANet-full on DenseNet161 at 192x608, float32, with its metadata: the largest file the export writes."""
    from banet_tf.deploy.export import convert, export_saved_model
    from banet_tf.models.estimator import build_banet

    model = build_banet("full", "densenet161", (192, 608))
    saved = export_saved_model(model, os.path.join(folder, "saved_model"))
    content = metadata.embed(convert(saved, "float32"), {"variant": "full", "backbone": "densenet161",
                                                         "format": "float32", "input": {"size": [192, 608]}})
    path = os.path.join(folder, "banet_float32.tflite")
    fileio.write_bytes(path, content)
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        path = args.model or build_densenet161(folder)
        keys = ("read_ms", "digest_check_ms", "interpreter_load_ms", "first_invoke_ms")
        times: dict[str, list[float]] = {key: [] for key in keys}
        for _ in range(args.runs):
            marks = [time.perf_counter()]
            with open(path, "rb") as f:
                content = f.read()
            marks.append(time.perf_counter())
            _, holds = metadata.verified(content, path)
            marks.append(time.perf_counter())
            interpreter = interpreter_of(2, model_content=content)
            interpreter.allocate_tensors()
            marks.append(time.perf_counter())
            details = interpreter.get_input_details()[0]
            interpreter.set_tensor(details["index"], np.zeros(details["shape"], details["dtype"]))
            interpreter.invoke()
            marks.append(time.perf_counter())
            del interpreter
            for key, a, b in zip(keys, marks, marks[1:], strict=False):
                times[key].append(1000.0 * (b - a))
        size = os.path.getsize(path)
    result = {"model": args.model or "BANet-full densenet161 192x608 float32 (random weights)",
              "size_mb": round(size / 1e6, 1), "digest_holds": holds, "runs": args.runs, "cpu": cpu_description(),
              **{key: round(float(np.median(value)), 1) for key, value in times.items()}}
    to_depth = sum(result[key] for key in keys)
    result["check_share_of_first_depth"] = round(result["digest_check_ms"] / to_depth, 3)
    print(f"{result['model']}: {result['size_mb']} MB on {result['cpu']['name']}: read {result['read_ms']} ms, "
          f"digest check {result['digest_check_ms']} ms, interpreter load {result['interpreter_load_ms']} ms, "
          f"first invoke {result['first_invoke_ms']} ms; the check is "
          f"{100 * result['check_share_of_first_depth']:.1f} % of the {to_depth:.0f} ms from the file to its first "
          f"depth (medians of {args.runs})")
    fileio.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
