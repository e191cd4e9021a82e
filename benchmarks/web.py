"""Each `.tflite` of an export in the browser (LiteRT.js, headless Chromium) beside the host's `ai_edge_litert`.

    ./dev python benchmarks/web.py runs/<run>/export [--threads 2] [--runs 20] [--webgpu-runs 3]

For every file: the median ms of one invocation under the host's LiteRT
interpreter (XNNPACK) with `--threads` threads, timed before and after the
browser's runs; the browser's median on WASM (LiteRT.js's threaded build,
the page cross-origin isolated, the same thread count); the ratio of the
two; and, where Chromium gives WebGPU, its median and how many ops it ran
on the GPU. Headless Chromium here has SwiftShader, a GPU in software: its
WebGPU times say where the ops run, not how fast a real GPU is. Prints a
Markdown table with the CPU named and writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf import fileio  # noqa: E402
from banet_tf.errors import MissingFileError, run  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python benchmarks/web.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("export_dir", help="an export folder (runs/<run>/export)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads, host and browser alike (default 2)")
    parser.add_argument("--runs", type=int, default=20, help="timed invocations per file on the CPU (default 20)")
    parser.add_argument("--webgpu-runs", type=int, default=3,
                        help="timed invocations per file on WebGPU (default 3; 0 leaves WebGPU out)")
    parser.add_argument("--out", default=None, help="JSON output (default <export_dir>/web_benchmark.json)")
    args = parser.parse_args(argv)
    for name in ("threads", "runs"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.webgpu_runs < 0:
        parser.error(f"--webgpu-runs must be >= 0, got {args.webgpu_runs}")
    return args


def host_ms(path: str, threads: int, runs: int) -> float:
    """The median ms of one invocation under the host's LiteRT interpreter."""
    from banet_tf.runtime.litert import DepthModel

    return DepthModel(path, threads=threads).benchmark(runs, warmup=3)["median_ms"]


def main(argv=None) -> int:
    args = parse_args(argv)
    from banet_tf.runtime import browser
    from banet_tf.runtime.litert import cpu_description
    from banet_tf.runtime.web_server import model_list

    if not os.path.isdir(args.export_dir):
        raise MissingFileError(f"export folder not found: {args.export_dir}")
    reason = browser.missing()
    if reason is not None:
        raise MissingFileError(f"the browser benchmark needs {reason}")
    names = [entry["name"] for entry in model_list(args.export_dir)]
    paths = {name: os.path.join(args.export_dir, name) for name in names}
    print(f"host before: {', '.join(names)} on {args.threads} thread(s)", flush=True)
    before = {name: host_ms(path, args.threads, args.runs) for name, path in paths.items()}
    expressions = ["window.banet.webgpuStatus()", "crossOriginIsolated"]
    timed = [{"model": n, "backend": "wasm", "threads": args.threads, "runs": args.runs} for n in names]
    if args.webgpu_runs:
        timed += [{"model": n, "backend": "webgpu", "threads": args.threads, "runs": args.webgpu_runs} for n in names]
    expressions += [f"window.banet.time({json.dumps(call)})" for call in timed]
    print("browser: WASM" + (" and WebGPU" if args.webgpu_runs else ""), flush=True)
    with browser.BrowserPage(args.export_dir) as page:
        out = page.evaluate(expressions, query=f"model={names[0]}&backend=wasm", timeout_s=1800)
    gpu, isolated, *timings = out["results"]
    wasm, webgpu = timings[: len(names)], timings[len(names):]
    print("host after", flush=True)
    after = {name: host_ms(path, args.threads, args.runs) for name, path in paths.items()}
    cpu = cpu_description()
    rows = []
    for i, name in enumerate(names):
        row = {"file": name, "host_ms": [round(before[name], 2), round(after[name], 2)],
               "wasm": wasm[i].get("value") or {"error": wasm[i].get("error")}}
        if webgpu and gpu.get("available"):
            row["webgpu"] = webgpu[i].get("value") or {"error": webgpu[i].get("error")}
        rows.append(row)
    result = {"date": datetime.date.today().isoformat(), "cpu": cpu, "threads": args.threads,
              "litertjs": browser.litertjs_version(), "cross_origin_isolated": isolated, "webgpu_adapter": gpu,
              "rows": rows}
    fileio.write_json(args.out or os.path.join(args.export_dir, "web_benchmark.json"), result)
    print(f"\n{cpu['name']} ({cpu['cpus']} CPUs, int8 dot products: {cpu['int8_dot_product'] or 'none'}), "
          f"{args.threads} thread(s), LiteRT.js {result['litertjs']}, cross-origin isolated: {isolated}; "
          f"WebGPU: {gpu.get('vendor', '')} {gpu.get('architecture', '') or gpu.get('reason', '')}\n")
    print("| file | host ms (before, after) | WASM ms | WASM / host | WebGPU ms | ops on the GPU |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        host = sum(row["host_ms"]) / 2
        wasm_ms = row["wasm"].get("medianMs")
        ratio = f"{wasm_ms / host:.2f}x" if wasm_ms else row["wasm"].get("error", "")
        gpu_row = row.get("webgpu") or {}
        placement = gpu_row.get("placement") or {}
        ops = (f"{placement['gpu']} of {placement['ops']}" if placement else gpu_row.get("error", "-"))
        print(f"| {row['file']} | {row['host_ms'][0]:.1f}, {row['host_ms'][1]:.1f} | "
              f"{wasm_ms:.1f} | {ratio} | {gpu_row.get('medianMs', float('nan')):.0f} | {ops} |"
              if wasm_ms else f"| {row['file']} | {host:.1f} | - | {ratio} | - | {ops} |")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
