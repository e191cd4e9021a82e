"""The parity report: every exported model scored like the Keras model, on the split and the Middlebury photo.

`parity.json` and `parity.md` in the export folder: per model, under
XNNPACK and (each quantized file) under LiteRT's builtin kernels, its size,
LiteRT latency, the nine metrics and their deltas against the Keras model,
its pixel-wise difference from the float32 depth, and for int8 the
float-layer selection step by step with its latency cost and the layers with
the largest quantization error. `breaches` is the export's gate.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile

import keras
import numpy as np

from banet_tf import fileio
from banet_tf.data.middlebury import load_motorcycle
from banet_tf.data.pipeline import build_dataset
from banet_tf.deploy.depth_scale import describe as describe_scale
from banet_tf.deploy.scoring import relative_difference
from banet_tf.metrics import METRIC_NAMES, compute_depth_metrics
from banet_tf.runtime.imaging import fit_to_input, restore_to_image
from banet_tf.runtime.litert import DepthModel, paired_times_ms
from banet_tf.training.evaluation import evaluate, evaluate_predictions

QUANTIZED = ("float16", "dynamic", "int8", "int8_gpu", "integer", "qat_int8")
# The suffix of a quantized file's row under LiteRT's builtin kernels, without XNNPACK: what a runtime built
# without it, other delegates and an NPU's CPU fallback run. Their int8 kernels requantize in fixed point
# where XNNPACK's do in float, and round differently; the gate holds on XNNPACK's rows, and the report says
# how the builtin rows fare against the same limits (`builtin_breaches`).
BUILTIN = " (builtin kernels)"
# Pairs of invocations (or `--latency-runs`, if more) that time the int8 model beside the all-int8 one,
# in turn (`litert.paired_times_ms`); the cost is the median of each pair's own ratio (`paired_cost`).
# Pairs let host contention fall on both models alike; docs/int8.md has the figures.
# 1000 pairs take about 10 s.
COST_PAIRS = 1000


@dataclasses.dataclass(frozen=True)
class ParityOptions:
    """`limits`: the largest |AbsRel delta|, |d25 delta| (points) and SILog increase of a quantized model;
    `gate_on`: "split", or "all" to gate the Middlebury photo too; `samples`: the split's first N (None: all)."""

    limits: dict
    threads: int = 2
    latency_runs: int = 20
    samples: int | None = None
    gate_on: str = "split"


def middlebury_metrics(depth) -> dict:
    """The nine metrics of a depth of the real Middlebury scene (`middlebury_depth_of`), at its own resolution."""
    return compute_depth_metrics(depth, load_motorcycle()[1])


def middlebury_depth_of(predict, input_size):
    """A predictor's depth of the Middlebury photo, at the photo's resolution."""
    network_input, placement = fit_to_input(load_motorcycle()[0], input_size)
    return restore_to_image(predict(network_input), placement)


def float_cost(int8_path: str, all_int8: bytes | None, threads: int, runs: int) -> dict:
    """The int8 model's latency beside the all-int8 one of the same network, timed in turn under LiteRT.

    `float_layers_latency_cost` is `paired_cost` of the two models' times,
    pair by pair; the two latencies are each model's median.
    """
    if all_int8 is None:  # nothing beyond the float tail was kept float: the model is the all-int8 one
        return {"int8_latency_ms": None, "all_int8_latency_ms": None, "float_layers_latency_cost": 0.0}
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "all_int8.tflite")
        with open(path, "wb") as f:
            f.write(all_int8)
        models = [DepthModel(int8_path, threads=threads), DepthModel(path, threads=threads)]
        pairs = max(runs, COST_PAIRS)
        selected, base = paired_times_ms(models[0].timed_call(), models[1].timed_call(), pairs)
    return {"int8_latency_ms": float(np.median(selected)), "all_int8_latency_ms": float(np.median(base)),
            "float_layers_latency_cost": paired_cost(selected, base), "pairs": pairs}


def paired_cost(selected, base) -> float:
    """The median over pairs of `selected[p] / base[p] - 1`: each pair's two models side by side.

    A busy neighbour that slows one pair slows both of its models, and so
    moves that pair's ratio far less than its times; the median then sets
    aside the pairs where it hit only one of them.
    """
    selected, base = np.asarray(selected, dtype=float), np.asarray(base, dtype=float)
    if selected.shape != base.shape or not selected.size:
        raise ValueError(f"paired_cost needs one time per pair for both models; got {selected.size} and "
                         f"{base.size}")
    return float(np.median(selected / base)) - 1


def int8_markdown(report: dict) -> str:
    lines = ["### int8: what stays float, and where the error enters\n",
             "| tried float | kept | median \\|int8 - float32\\| / float32 (calibration images) |", "|---|---|---|"]
    for step in report["selection"]:
        lines.append(f"| {step['tried'] or '- (all int8 but the float tail)'} | {'yes' if step['kept'] else 'no'} | "
                     f"{100 * step['median_relative_difference']:.2f} % |")
    if report.get("all_int8_latency_ms"):
        lines.append(f"\nLatency: {report['int8_latency_ms']:.2f} ms against {report['all_int8_latency_ms']:.2f} ms "
                     f"all-int8, medians of {report['pairs']} invocations each in turn; the float layers cost "
                     f"{100 * report['float_layers_latency_cost']:+.1f} %, the median of each pair's own ratio.\n")
    lines += ["\nLargest per-layer errors (QuantizationDebugger; each op on its own int8 inputs):\n",
              "| tensor | RMSE / std | RMSE / scale |", "|---|---|---|"]
    lines += [f"| `{row['tensor']}` | {row['rmse_over_std']:.4f} | {row['rmse_over_scale']:.3f} |"
              for row in report["layer_errors"]]
    return "\n".join(lines) + "\n"


def parity_rows(rows: dict, reference: str = "keras") -> dict:
    """Adds `delta` (metric - reference's) to each row's metrics, per evaluation set."""
    for row in rows.values():
        row["delta"] = {}
        for data_name, metrics in row["metrics"].items():
            base = rows[reference]["metrics"][data_name]
            row["delta"][data_name] = {k: metrics[k] - base[k] for k in METRIC_NAMES}
    return rows


def breaches(rows: dict, limits: dict, gated=None) -> list[str]:
    """Each threshold a quantized model breaks, as a sentence (on the evaluation sets in `gated`, default all).

    The AbsRel and d25 limits are two-sided, as parity is: a quantized model
    that scores better than float beyond them also differs from it (usually
    QAT, whose fine-tuning moves the weights). The sentence says which way.
    """
    def direction(better):
        return " (better than float)" if better else ""

    found = []
    for label, row in rows.items():
        if label.removesuffix(BUILTIN) not in QUANTIZED:
            continue
        for data_name, delta in row["delta"].items():
            if gated is not None and data_name not in gated:
                continue
            if abs(delta["absrel"]) > limits["absrel"]:
                found.append(f"{label} on {data_name}: |delta AbsRel| {abs(delta['absrel']):.2f} > {limits['absrel']}"
                             + direction(delta["absrel"] < 0))
            if abs(delta["d25"]) > limits["d25"]:
                found.append(f"{label} on {data_name}: |delta d25| {abs(delta['d25']):.2f} > {limits['d25']}"
                             + direction(delta["d25"] > 0))
            if delta["silog"] > limits["silog"]:
                found.append(f"{label} on {data_name}: delta SILog {delta['silog']:+.2f} > +{limits['silog']}")
    return found


def parity_markdown(rows: dict) -> str:
    lines = []
    for data_name in next(iter(rows.values()))["metrics"]:
        lines.append(f"### {data_name}\n")
        lines.append("| model | size (MB) | latency (ms) | " + " | ".join(METRIC_NAMES) + " |")
        lines.append("|" + "---|" * (len(METRIC_NAMES) + 3))
        for label, row in rows.items():
            size = "-" if row["size_mb"] is None else f"{row['size_mb']:.2f}"
            latency = "-" if row["latency_ms"] is None else f"{row['latency_ms']:.1f}"
            cells = []
            for name in METRIC_NAMES:
                value, delta = row["metrics"][data_name][name], row["delta"][data_name][name]
                cells.append(f"{value:.2f}" if label == "keras" else f"{value:.2f} ({delta:+.2f})")
            lines.append(f"| {label} | {size} | {latency} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _score(options: ParityOptions, model, model_path, dataset, data_name, files, input_size, out) -> dict:
    """Each model's row: its file, size, LiteRT latency, metrics on the split and Middlebury, and its
    median relative difference from the float32 `.tflite`'s depth on both."""
    def keras_predict(image):
        return keras.ops.convert_to_numpy(model(image[None], training=False))[0, ..., 0]

    # Files named from the export folder `out`, as export.json names them: the same report wherever the run lies.
    rows = {"keras": {"file": os.path.relpath(model_path, out),
                      "size_mb": os.path.getsize(model_path) / 1e6,
                      "latency_ms": None,
                      "metrics": {data_name: evaluate(model, dataset)["metrics"],
                                  "middlebury": middlebury_metrics(middlebury_depth_of(keras_predict, input_size))}}}
    # Each file under XNNPACK, then each quantized one under LiteRT's builtin kernels (`BUILTIN`).
    runtimes = {fmt: DepthModel(path, threads=options.threads) for fmt, path in files.items()}
    runtimes.update({builtin_label(fmt): DepthModel(path, threads=options.threads, kernels="builtin")
                     for fmt, path in files.items() if fmt in QUANTIZED})
    middlebury_depth = {label: middlebury_depth_of(runtime.predict, input_size) for label, runtime in runtimes.items()}
    split_depth = {label: [] for label in runtimes}

    def recorded(label):  # each model's depths of the split, to compare pixel by pixel with float32's
        def predict(image):
            split_depth[label].append(runtimes[label].predict(image))
            return split_depth[label][-1]
        return predict

    for label, runtime in runtimes.items():
        rows[label] = {"file": os.path.relpath(runtime.path, out),
                       "size_mb": os.path.getsize(runtime.path) / 1e6,
                       "kernels": "builtin" if label.endswith(BUILTIN) else "xnnpack",
                       "latency_ms": runtime.benchmark(options.latency_runs)["median_ms"],
                       "middlebury_vs_float32": 100.0 * relative_difference([middlebury_depth[label]],
                                                                            [middlebury_depth["float32"]]),
                       "metrics": {data_name: evaluate_predictions(recorded(label), dataset)["metrics"],
                                   "middlebury": middlebury_metrics(middlebury_depth[label])}}
        print(f"  {label}: AbsRel {rows[label]['metrics'][data_name]['absrel']:.2f}, "
              f"{rows[label]['latency_ms']:.1f} ms median over {options.latency_runs} runs, {options.threads} threads")
    for label in runtimes:
        rows[label]["split_vs_float32"] = 100.0 * relative_difference(split_depth[label], split_depth["float32"])
    return parity_rows(rows)


def builtin_label(fmt: str) -> str:
    """The parity row of `fmt` under LiteRT's builtin kernels."""
    return fmt + BUILTIN


def write_parity(options: ParityOptions, model, model_path, data, index, export, input_size, out) -> list[str]:
    """Scores every model on the split and the Middlebury photo, writes parity.json/.md; returns the breaches.

    `export`: the export's files, its int8 report and the all-int8 content, its depth scale corrections
    (`export_run.ExportResult`).
    """
    files, int8_report, depth_scales = export.files, export.int8_report, export.depth_scales
    index = index.head(options.samples)
    data_name = f"{data.dataset} {index.split} ({len(index)} images)"
    print(f"parity on {data_name} and the Middlebury scene")
    rows = _score(options, model, model_path, build_dataset(index, data, "eval", 1), data_name, files, input_size,
                  out)
    limits = dict(options.limits)
    gated = [data_name, "middlebury"] if options.gate_on == "all" else [data_name]
    # The gate holds on XNNPACK's rows; the builtin kernels' rows are measured against the same limits.
    failed = breaches({k: r for k, r in rows.items() if r.get("kernels") != "builtin"}, limits, gated)
    builtin_failed = breaches({k: r for k, r in rows.items() if r.get("kernels") == "builtin"}, limits, gated)
    int8_float = None
    if int8_report is not None:
        int8_float = {"selection": int8_report.selection, "layer_errors": int8_report.layer_errors,
                      **float_cost(files["int8"], export.all_int8, options.threads, options.latency_runs)}
    fileio.write_json(os.path.join(out, "parity.json"), {"rows": rows, "limits": limits, "gated": gated,
                                                          "breaches": failed, "builtin_breaches": builtin_failed,
                                                          "int8_float_layers": int8_float,
                                                          "depth_scale": depth_scales or {},
                                                          "threads": options.threads,
                                                          "latency_runs": options.latency_runs})

    def versus_float32(key):
        return ", ".join(f"{label} {row[key]:.2f} %" for label, row in rows.items()
                         if label.removesuffix(BUILTIN) in QUANTIZED)

    markdown = parity_markdown(rows) + "\n"
    if any(label.removesuffix(BUILTIN) in QUANTIZED for label in rows):
        markdown += "Median relative difference from the float32 depth, pixel by pixel: " \
            f"on {data_name} {versus_float32('split_vs_float32')}; on the Middlebury photo " \
            f"{versus_float32('middlebury_vs_float32')}.\n\n"
        markdown += "With LiteRT's builtin kernels (no XNNPACK), against the same limits: " + (
            "; ".join(builtin_failed) if builtin_failed else "every quantized file within them") + ".\n\n"
    for fmt, scale in (depth_scales or {}).items():
        markdown += f"{fmt}: {describe_scale(scale)}.\n\n"
    markdown += "" if int8_float is None else int8_markdown(int8_float)
    fileio.write_text(os.path.join(out, "parity.md"), markdown)
    print(markdown)
    print(f"wrote {os.path.join(out, 'parity.json')} and parity.md")
    return failed
