"""LiteRT latency of every BANet variant, float32 and int8, against the compute floor of its MACs.

    python benchmarks/latency.py                                   # mobilenet_v2 at 192x608
    python benchmarks/latency.py --backbone densenet161 --input-size 384x512 --variants full vanilla

For each variant: build it (random weights, and BN statistics that differ
from layer to layer as in a trained model: `trained_like_statistics`),
export the SavedModel, convert float32 and int8 with the project's
export code (builtin ops only; int8 calibrated on a few random frames), then
time `invoke` under LiteRT with `--threads` threads: warm-up, then
`--runs` (at least 50) rounds of one invocation of every model in turn.
Prints a table with MACs, median latencies, the int8/float32 ratio, the
int8 time and MAC throughput relative to vanilla int8 and the float32 MAC
throughput relative to vanilla float32 (each ratio the median of the ratios
within a round, which hold on a shared host where the
medians move), the goals each variant meets, and writes it all as JSON
with the CPU it ran on.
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
from banet_tf.config import BACKBONES, VARIANTS, parse_input_size  # noqa: E402
from banet_tf.errors import run  # noqa: E402
from banet_tf.runtime.litert import cpu_description  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backbone", default="mobilenet_v2", choices=BACKBONES, help="default mobilenet_v2")
    parser.add_argument("--input-size", default="192x608", help="HxW, multiples of 32 (default 192x608)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS,
                        help="variants to time (default all six; vanilla is always included as the reference)")
    parser.add_argument("--runs", type=int, default=100,
                        help="timed invocations per model, one of each model per round (default 100, min 50)")
    parser.add_argument("--threads", type=int, default=2, help="LiteRT threads (default 2)")
    parser.add_argument("--calibration-samples", type=int, default=4, help="random frames for int8 (default 4)")
    parser.add_argument("--out", help="JSON result (default runs/bench/latency_<backbone>_<HxW>.json)")
    args = parser.parse_args(argv)
    try:
        args.input_size = parse_input_size(args.input_size)
    except ValueError as error:
        parser.error(str(error))
    if args.runs < 50:
        parser.error(f"--runs must be at least 50, got {args.runs}")
    if args.threads < 1 or args.calibration_samples < 1:
        parser.error("--threads and --calibration-samples must be >= 1")
    if "vanilla" not in args.variants:
        args.variants = ["vanilla", *args.variants]
    h, w = args.input_size
    args.out = args.out or os.path.join("runs", "bench", f"latency_{args.backbone}_{h}x{w}.json")
    return args


def trained_like_statistics(model, seed: int = 0) -> None:
    """Gives every BatchNormalization layer its own scale, offset and statistics, as training does.

    Freshly built BNs are all the identity (gamma 1, beta 0, mean 0,
    variance 1). The converter then drops them or merges the BNs that the
    D2S modules of different roles apply to the same stage, and the model
    times faster than any trained one would. The values do not matter
    otherwise: latency does not depend on them.
    """
    import keras

    rng = np.random.default_rng(seed)
    stack = [model]
    while stack:
        layer = stack.pop()
        stack.extend(getattr(layer, "layers", []))
        if isinstance(layer, keras.layers.BatchNormalization):
            shape = layer.moving_mean.shape
            for variable, low, high in ((layer.moving_mean, -0.2, 0.2), (layer.moving_variance, 0.5, 1.5),
                                        (layer.gamma, 0.5, 1.5), (layer.beta, -0.2, 0.2)):
                if variable is not None:
                    variable.assign(rng.uniform(low, high, shape).astype("float32"))


def convert_variant(variant: str, args, workdir: str) -> dict:
    from banet_tf.deploy.export import convert, export_saved_models, int8_float_reference
    from banet_tf.deploy.fold import fold_output_batchnorms
    from banet_tf.deploy.forms import GPU_PRECISIONS, PRECISIONS, choose_forms, describe
    from banet_tf.models.estimator import build_banet
    from banet_tf.summary import summarize

    model = build_banet(variant, args.backbone, args.input_size)
    trained_like_statistics(model)
    macs = summarize(model)["macs"]["total"]
    fold_output_batchnorms(model)  # as the export does
    # Each precision's forms timed and kept, as the export does.
    forms = {precision: {"formats": [precision], "chosen": choose_forms(model, args.threads, precision=precision,
                                                                        gpu=precision in GPU_PRECISIONS)}
             for precision in PRECISIONS}
    folder = os.path.join(workdir, variant)
    saved = export_saved_models(model, folder, forms, folder)
    rng = np.random.default_rng(0)
    frames = [rng.uniform(0, 255, (1, *args.input_size, 3)).astype(np.float32)
              for _ in range(args.calibration_samples)]
    row = {"variant": variant, "macs": int(macs), "forms": forms}
    float_content = None
    for fmt in ("float32", "int8"):
        start = time.perf_counter()
        # All int8 but the float tail: the float-layer selection needs trained weights and real images.
        content = convert(saved[fmt], fmt, (lambda: iter(frames)) if fmt == "int8" else None,
                          float_content=int8_float_reference(saved, float_content) if fmt == "int8" else None,
                          select=False)
        float_content = float_content or content
        path = os.path.join(folder, f"{fmt}.tflite")
        fileio.write_bytes(path, content)
        row[fmt] = {"path": path, "size_mb": round(len(content) / 1e6, 2),
                    "convert_s": round(time.perf_counter() - start, 1)}
    print(f"  {variant}: converted float32 and int8; head forms, "
          + "; ".join(f"{precision}: {describe(report['chosen'])}" for precision, report in forms.items()), flush=True)
    return row


def time_models(rows: list[dict], args) -> None:
    """Times every converted model in turn, one invocation of each per round, once all conversions are done.

    Timing waits until then so that no conversion's leftover work in the
    process runs alongside a measurement. The ratios the goals read (each
    int8 model against vanilla int8, and against its own float32) are the
    medians of the ratios within each round (`interleaved_times_ms`): on a
    shared host a model's median over a block of its own runs moved by up to
    1.8x from one run of this script to the next, where the ratio within a
    round holds.
    """
    from banet_tf.runtime.litert import DepthModel, interleaved_times_ms

    models = [(row, fmt, DepthModel(row[fmt].pop("path"), threads=args.threads))
              for row in rows for fmt in ("float32", "int8")]
    print(f"  timing {len(models)} models in turn, {args.runs} rounds", flush=True)
    times = interleaved_times_ms([model.timed_call() for _, _, model in models], args.runs, warmup=5)
    by_model = {(row["variant"], fmt): np.asarray(t) for (row, fmt, _), t in zip(models, times, strict=True)}
    for row, fmt, model in models:
        t = by_model[row["variant"], fmt]
        row[fmt].update({"median_ms": round(float(np.median(t)), 2), "p90_ms": round(float(np.percentile(t, 90)), 2),
                         "ops": len(model.op_names())})
        print(f"  {row['variant']} {fmt}: {row[fmt]['median_ms']:.1f} ms median of {args.runs} "
              f"({row[fmt]['ops']} ops)", flush=True)
    def ratio(model, reference):  # the median of the two models' ratios within each round
        return round(float(np.median(by_model[model] / by_model[reference])), 3)

    for row in rows:
        variant = row["variant"]
        row["int8_over_float32"] = ratio((variant, "int8"), (variant, "float32"))
        row["int8_time_vs_vanilla"] = ratio((variant, "int8"), ("vanilla", "int8"))
        row["float32_time_vs_vanilla"] = ratio((variant, "float32"), ("vanilla", "float32"))


def table(rows: list[dict]) -> str:
    """The markdown table; fills in each row's MACs and MAC throughputs against vanilla's."""
    vanilla = next(r for r in rows if r["variant"] == "vanilla")
    lines = ["| variant | G MACs | float32 ms | int8 ms | int8 / float32 | int8 time vs vanilla | "
             "int8 MAC throughput vs vanilla | float32 MAC throughput vs vanilla | floor (MACs vs vanilla) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        macs = r["macs"] / vanilla["macs"]
        r["macs_vs_vanilla"] = round(macs, 3)
        r["int8_throughput_vs_vanilla"] = round(macs / r["int8_time_vs_vanilla"], 3)
        r["float32_throughput_vs_vanilla"] = round(macs / r["float32_time_vs_vanilla"], 3)
        lines.append(f"| {r['variant']} | {r['macs'] / 1e9:.2f} | {r['float32']['median_ms']:.1f} | "
                     f"{r['int8']['median_ms']:.1f} | {r['int8_over_float32']:.2f} | "
                     f"{r['int8_time_vs_vanilla']:.2f}x | {r['int8_throughput_vs_vanilla']:.0%} | "
                     f"{r['float32_throughput_vs_vanilla']:.0%} | {macs:.2f}x |")
    return "\n".join(lines)


# The speed goals: every variant's int8 model at >= 80 % of vanilla int8's MAC throughput and at no
# more than vanilla's int8/float32 ratio (the head must not dilute what int8 buys); with a DenseNet
# backbone, full int8 at <= 1.25x vanilla's time. Where int8 has dot products, int8 at <= 0.5x its own
# float32 latency too. Where it has none (int8 GEMMs no faster than float32), float32's MAC throughput
# against vanilla float32's, >= 80 % too, stands in for int8's on a CPU that has them (float32 GEMMs
# are fast on both kinds).
THROUGHPUT_GOAL = 0.8
INT8_OVER_FLOAT_GOAL = 0.5
DENSENET_FULL_GOAL = 1.25


def goals(rows: list[dict], backbone: str, int8_dot_product: str | None) -> dict:
    """Which variants meet each speed goal of this CPU's kind (after `table`, which fills in the ratios).

    `int8_dot_product` is `cpu_description`'s: None on a CPU whose int8 GEMMs are no faster than float32.
    """
    vanilla = next(r for r in rows if r["variant"] == "vanilla")
    met = {f"int8_throughput_vs_vanilla >= {THROUGHPUT_GOAL}":
           {r["variant"]: r["int8_throughput_vs_vanilla"] >= THROUGHPUT_GOAL for r in rows}}
    if int8_dot_product:
        met[f"int8_over_float32 <= {INT8_OVER_FLOAT_GOAL}"] = {
            r["variant"]: r["int8_over_float32"] <= INT8_OVER_FLOAT_GOAL for r in rows}
    else:
        met[f"float32_throughput_vs_vanilla >= {THROUGHPUT_GOAL} (no int8 dot products: the stand-in)"] = {
            r["variant"]: r["float32_throughput_vs_vanilla"] >= THROUGHPUT_GOAL for r in rows}
    met[f"int8_over_float32 <= vanilla's ({vanilla['int8_over_float32']:.2f})"] = {
        r["variant"]: r["int8_over_float32"] <= vanilla["int8_over_float32"] for r in rows}
    if backbone.startswith("densenet"):
        met[f"int8_time_vs_vanilla <= {DENSENET_FULL_GOAL} (full)"] = {
            r["variant"]: r["int8_time_vs_vanilla"] <= DENSENET_FULL_GOAL for r in rows if r["variant"] == "full"}
    return met


def main(argv=None) -> int:
    args = parse_args(argv)
    h, w = args.input_size
    cpu = cpu_description()
    print(f"{args.backbone} at {h}x{w}, {args.threads} threads, median of {args.runs} runs; CPU {cpu['name']} "
          f"({cpu['cpus']} cores), int8 dot products: {cpu['int8_dot_product'] or 'none'}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="banet_latency_") as workdir:
        for variant in args.variants:
            rows.append(convert_variant(variant, args, workdir))
        time_models(rows, args)
    markdown = table(rows)
    print(markdown)
    met = goals(rows, args.backbone, cpu["int8_dot_product"])
    for goal, by_variant in met.items():
        print(f"{goal}: met by {', '.join(v for v, ok in by_variant.items() if ok) or 'none'}; "
              f"not by {', '.join(v for v, ok in by_variant.items() if not ok) or 'none'}")
    fileio.write_json(args.out, {"backbone": args.backbone, "input_size": [h, w], "threads": args.threads,
                                 "runs": args.runs, "rows": rows, "table": markdown, "goals": met, "cpu": cpu})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
