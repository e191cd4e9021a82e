"""Per-operator LiteRT timing of a .tflite model: each operator timed alone, as a one-operator model.

    python benchmarks/op_profile.py runs/kitti_full_mobilenet_v2/export/banet_int8.tflite
    python benchmarks/op_profile.py MODEL.tflite --top 20 --out runs/bench/ops.json

The Python interpreter has no per-operator profiler. This tool cuts the
model into one model per operator of its main subgraph: the same tensors,
constants and options, the operator's non-constant inputs as the model's
inputs and its outputs as the outputs. Each is timed under LiteRT like
the whole model (XNNPACK, `--threads` threads, warm-up, median of
`--runs`) on random inputs. The sum comes close to the whole model's
latency (printed beside it) but not exactly: operators alone lose the
cache reuse and fusion of a run through the whole graph. A benchmark, not
a test: nothing is asserted. It never imports TensorFlow.
"""

from __future__ import annotations

import argparse
import collections
import copy
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf import fileio  # noqa: E402
from banet_tf.errors import run  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="the .tflite file to profile")
    parser.add_argument("--threads", type=int, default=2, help="LiteRT threads (default 2)")
    parser.add_argument("--runs", type=int, default=20, help="timed invocations per operator (default 20)")
    parser.add_argument("--top", type=int, default=0,
                        help="print only the N slowest operators (default 0: all, in graph order)")
    parser.add_argument("--out", help="also write the rows and totals as JSON here")
    args = parser.parse_args(argv)
    if not os.path.isfile(args.model):
        parser.error(f"no such model file: {args.model}")
    if args.threads < 1 or args.runs < 1 or args.top < 0:
        parser.error("--threads and --runs must be >= 1 and --top >= 0")
    return args


def _median_ms(interpreter, runs: int, warmup: int = 3) -> float:
    from banet_tf.runtime.litert import invoke_times_ms

    return float(np.median(invoke_times_ms(interpreter, runs, warmup)))


def _random_inputs(interpreter, rng) -> None:
    for detail in interpreter.get_input_details():
        shape, dtype = detail["shape"], detail["dtype"]
        if np.issubdtype(dtype, np.floating):
            value = rng.uniform(-1.0, 1.0, shape).astype(dtype)
        elif dtype == np.bool_:
            value = rng.integers(0, 2, shape).astype(dtype)
        else:
            value = rng.integers(-8, 8, shape).astype(dtype)
        interpreter.set_tensor(detail["index"], value)


def profile(path: str, threads: int = 2, runs: int = 20) -> dict:
    """Times every operator of the model at `path` alone; returns `{"rows": [...], "model_ms": ...}`."""
    from ai_edge_litert.interpreter import Interpreter
    from ai_edge_litert.tools import flatbuffer_utils

    try:
        model = flatbuffer_utils.read_model(path)
    except Exception as error:  # the flatbuffer reader raises several kinds
        raise ValueError(f"{path} is not a readable .tflite model: {error}") from error
    if len(model.subgraphs) != 1:
        raise ValueError(f"{path} has {len(model.subgraphs)} subgraphs; only single-subgraph models are profiled")
    graph = model.subgraphs[0]

    def constant(tensor: int) -> bool:
        data = model.buffers[graph.tensors[tensor].buffer].data if graph.tensors[tensor].buffer else None
        return data is not None and len(data) > 0

    rng = np.random.default_rng(0)
    rows = []
    for index, op in enumerate(graph.operators):
        single, subgraph = copy.copy(model), copy.copy(graph)
        subgraph.operators = [op]
        subgraph.inputs = np.array([t for t in op.inputs if t >= 0 and not constant(t)], dtype=np.int32)
        subgraph.outputs = np.array(list(op.outputs), dtype=np.int32)
        single.subgraphs, single.signatureDefs = [subgraph], []
        interpreter = Interpreter(model_content=bytes(flatbuffer_utils.convert_object_to_bytearray(single)),
                                  num_threads=threads)
        interpreter.allocate_tensors()
        _random_inputs(interpreter, rng)
        output = graph.tensors[op.outputs[0]]
        name = output.name.decode() if isinstance(output.name, bytes) else str(output.name)
        rows.append({"index": index, "op": flatbuffer_utils.opcode_to_name(model, op.opcodeIndex),
                     "ms": round(_median_ms(interpreter, runs), 3), "output_shape": [int(d) for d in output.shape],
                     "output_type": flatbuffer_utils.type_to_name(output.type), "output": name})
    whole = Interpreter(model_path=path, num_threads=threads)
    whole.allocate_tensors()
    _random_inputs(whole, rng)
    by_op = collections.Counter()
    for row in rows:
        by_op[row["op"]] += row["ms"]
    return {"model": path, "threads": threads, "runs": runs, "rows": rows,
            "sum_ms": round(sum(r["ms"] for r in rows), 2), "model_ms": round(_median_ms(whole, runs), 2),
            "by_op": {op: round(ms, 2) for op, ms in by_op.most_common()}}


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        result = profile(args.model, args.threads, args.runs)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    rows = result["rows"]
    if args.top:
        rows = sorted(rows, key=lambda r: -r["ms"])[:args.top]
    for r in rows:
        print(f"{r['index']:4d} {r['op']:20s} {r['ms']:8.2f} ms  {str(r['output_shape']):22s} "
              f"{r['output_type']:8s} {r['output'][:80]}")
    print(f"{len(result['rows'])} operators: {result['sum_ms']:.1f} ms alone, the whole model "
          f"{result['model_ms']:.1f} ms ({args.threads} threads, median of {args.runs})")
    for op, ms in result["by_op"].items():
        print(f"  {op:20s} {ms:8.2f} ms")
    if args.out:
        fileio.write_json(args.out, result)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
