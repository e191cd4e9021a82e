"""`deploy/export_tflite.py`: SavedModel and TFLite export of a trained run, with a parity report.

    python deploy/export_tflite.py                      # the newest run under runs/
    python deploy/export_tflite.py --run runs/kitti_full_mobilenet_v2 --formats float32 int8

Writes `<run>/export/`: `saved_model/` (signature `serving_default`, static
(1, H, W, 3) float32 RGB in [0, 255] to (1, H, W, 1) metres),
`banet_<format>.tflite` for each format (with `--qat` also
`banet_qat_int8.tflite`, fine-tuned with fake quantization in its own process,
and `qat.json`; the depth scale of both int8 files is corrected against the
float32 depth on training images, `banet_tf.deploy.depth_scale`),
`export.json` (ops, input/output
types of each file, and where LiteRT.js's WebGPU runtime puts its ops,
measured in headless Chromium where it is at hand), and the parity report
`parity.json` / `parity.md`: the Keras model, the float32 `.tflite` and each
quantized one scored with the same metric code on the run's validation split
and on the real Middlebury scene, with size, LiteRT latency and each metric's
delta against the Keras model. Exits 1 when a quantized model breaches a
threshold, 2 on bad input.

TensorFlow and the export's modules load inside `main`, once the arguments are checked, so that `--help`
and argument errors are immediate (the reason `FORMATS` is repeated here).
"""

from __future__ import annotations

import argparse
import os
import sys

from banet_tf import fileio
from banet_tf.commands import prog
from banet_tf.config import DataConfig, from_dict, read_run_config, run_setting
from banet_tf.deploy import qat_options
from banet_tf.errors import run

# `export.FORMATS`, repeated so that `--help` and argument errors do not wait for TensorFlow
# to load (a test checks that the two agree).
FORMATS = ("float32", "float16", "dynamic", "int8", "int8_gpu", "integer")


def _add_quantization_arguments(parser) -> None:
    """The integer formats' flags: calibration, QAT, the float-layer selection, the depth scale."""
    parser.add_argument("--calibration-samples", type=int, default=64,
                        help="int8 calibration images from the run's training split (default 64)")
    parser.add_argument("--qat", action="store_true",
                        help="also quantization-aware fine-tuning (tfmot, in its own process) and its int8 export")
    qat_options.add_arguments(parser, prefix="qat-")
    parser.add_argument("--int8-target", type=float, default=2.0,
                        help="the median relative difference (%%) of the int8 depth from the float32 depth, on "
                             "calibration images, below which the float-layer selection stops (default 2)")
    parser.add_argument("--depth-scale-samples", type=int, default=128,
                        help="training images on whose ground-truth pixels the int8 and QAT int8 depth's mean scale "
                             "error against the float32 depth is measured, then folded into the final scaling to "
                             "metres (banet_tf.deploy.depth_scale; default 128; 0 leaves the scale as converted)")
    parser.add_argument("--all-int8", action="store_true",
                        help="int8 without the float-layer selection: everything int8 but Eq. 2-3, the sigmoid and "
                             "the metres (by default, groups of layers stay float while the int8 depth differs from "
                             "the float32 depth by more than --int8-target on calibration images)")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog=prog("python deploy/export_tflite.py"), description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--run", help="a run folder of training/fit.py (default: the newest under --runs)")
    source.add_argument("--model", help="a .keras model; its data comes from --dataset/--data-root")
    parser.add_argument("--runs", default="runs", help="where to look for the newest run (default runs)")
    parser.add_argument("--dataset", choices=("kitti", "diode", "csv"), help="dataset layout (with --model)")
    parser.add_argument("--data-root", help="dataset folder (with --model)")
    parser.add_argument("--split", help="split for the parity report (default: the run's validation split)")
    parser.add_argument("--out", help="export folder (default: <run>/export, or <model folder>/export)")
    parser.add_argument("--formats", nargs="+", default=list(FORMATS), choices=FORMATS,
                        help="post-training formats to write (default: all six; int8_gpu is int8 with the head "
                             "forms a GPU runs whole, written only where int8's own leave ops to the CPU; integer "
                             "has no float op, int8 weights and int8 or int16 activations, for an NPU)")
    parser.add_argument("--parity-samples", type=int, default=None,
                        help="score the first N samples of the split only (default: all)")
    parser.add_argument("--max-absrel-delta", type=float, default=1.0,
                        help="largest |AbsRel delta| of a quantized model, in points (default 1.0)")
    parser.add_argument("--max-d25-delta", type=float, default=1.0,
                        help="largest |d25 delta| of a quantized model, in points (default 1.0)")
    parser.add_argument("--max-silog-delta", type=float, default=1.0,
                        help="largest SILog increase of a quantized model (default 1.0)")
    parser.add_argument("--gate-on", choices=("split", "all"), default="split",
                        help="which scores the thresholds gate: the dataset split (default), or also the "
                             "Middlebury scene, which is always reported (a model trained on streets is off-domain "
                             "indoors, where its AbsRel is in the hundreds and point thresholds say little)")
    parser.add_argument("--threads", type=int, default=2, help="LiteRT threads for latency (default 2)")
    parser.add_argument("--latency-runs", type=int, default=20,
                        help="timed invocations per model in the parity table (default 20); the latency cost of "
                             "the int8 model's float layers is timed over max(this, 1000) pairs")
    parser.add_argument("--no-parity", action="store_true", help="export only, without the parity report")
    parser.add_argument("--gpu-placement", choices=("auto", "off"), default="auto",
                        help="auto (default): measure where LiteRT.js's WebGPU runtime puts each file's ops, in "
                             "headless Chromium (the page in banet_tf/web needs Chromium, Node and `npm ci` there; "
                             "where they are absent export.json says placement was not measured); off: do not "
                             "measure")
    parser.add_argument("--head-forms", choices=("timed", "fixed"), default=None,
                        help="timed: time each LiteRT form of the head's small convolutions here and keep the "
                             "fastest (timings move between runs, and with them the files' bytes); fixed: the forms "
                             "measured fastest on this kind of CPU (with or without int8 dot products), untimed, so "
                             "that two exports of one model write the same bytes (default: fixed for a run trained "
                             "with --deterministic, as the sample recipe is, else timed)")
    _add_quantization_arguments(parser)
    args = parser.parse_args(argv)
    # float32 first: int8 needs it, and parity compares against it; int8_gpu's forms come from int8's timings.
    args.formats = ["float32", *(fmt for fmt in FORMATS[1:] if fmt in args.formats)]
    for name in ("calibration_samples", "threads", "latency_runs"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.depth_scale_samples < 0:
        parser.error(f"--depth-scale-samples must be >= 0, got {args.depth_scale_samples}")
    qat_options.check(parser, args, prefix="qat-")
    if args.latency_runs < 20:
        parser.error("--latency-runs must be at least 20 for a stable median")
    if not args.int8_target > 0:
        parser.error(f"--int8-target must be > 0 (a percentage), got {args.int8_target}")
    if args.parity_samples is not None and args.parity_samples < 1:
        parser.error(f"--parity-samples must be >= 1, got {args.parity_samples}")
    return parser, args


def export_options(args) -> dict:
    """The `export_run.ExportOptions` fields of the command line."""
    return {"formats": tuple(args.formats), "calibration_samples": args.calibration_samples, "threads": args.threads,
            "all_int8": args.all_int8, "int8_target": args.int8_target / 100.0,
            "depth_scale_samples": args.depth_scale_samples, "gpu_placement": args.gpu_placement, "qat": args.qat,
            "qat_steps": args.qat_steps, "qat_flags": tuple(qat_options.forwarded(args, prefix="qat-")),
            "head_forms": args.head_forms}


def parity_options(args) -> dict:
    """The `parity.ParityOptions` fields of the command line."""
    return {"threads": args.threads, "latency_runs": args.latency_runs, "samples": args.parity_samples,
            "limits": {"absrel": args.max_absrel_delta, "d25": args.max_d25_delta, "silog": args.max_silog_delta},
            "gate_on": args.gate_on}


def _run_folder(parser, args):
    """`(model_path, data_config, train_split, val_split, out_dir, loss)` of a run folder (`--run`, or the
    newest under `--runs`). `loss` is `{"loss": name, "variance_focus": lambda}`, the run's training loss."""
    try:
        run = args.run or fileio.latest_run(args.runs)
    except FileNotFoundError as error:
        parser.error(str(error))
    config_path, model_path = os.path.join(run, "config.json"), os.path.join(run, "best.keras")
    for path in (config_path, model_path):
        if not os.path.isfile(path):
            parser.error(f"{run} is not a finished run: no {os.path.basename(path)}")
    saved = read_run_config(config_path)
    data = from_dict(DataConfig, saved["data"])
    val = args.split or run_setting(saved, "train", "val_split", config_path)
    loss = {key: run_setting(saved, "train", key, config_path) for key in ("loss", "variance_focus")}
    return model_path, data, data.split, val, args.out or os.path.join(run, "export"), loss


def main(argv=None) -> int:
    """Export, then the parity report, then the gate: 0, 1 for a parity breach; a bad model raises ExportError."""
    parser, args = parse_args(argv)
    if args.model:
        if not (args.dataset and args.data_root):
            parser.error("--model needs --dataset and --data-root (calibration and parity read that data)")
        if not os.path.isfile(args.model):
            parser.error(f"model file not found: {args.model}")
    else:
        model_path, data, train_split, val_split, out, loss = _run_folder(parser, args)

    # TensorFlow loads here, once the arguments are checked, so that `--help` and argument errors are immediate.
    from banet_tf.data.pipeline import naming_bad_files
    from banet_tf.data.registry import index_dataset
    from banet_tf.deploy import export_run, parity
    from banet_tf.deploy.export import input_size_of
    from banet_tf.models.estimator import load_model
    from banet_tf.training.evaluation import data_config_for_model, default_eval_split

    if args.model:
        model_path, model = args.model, load_model(args.model)
        data = data_config_for_model(model, args.dataset, args.data_root)
        train_split, val_split = "train", args.split or default_eval_split(args.dataset)
        out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.model)), "export")
        loss = {"loss": "silog" if args.dataset == "kitti" else "l1", "variance_focus": 0.85}
    else:
        model = load_model(model_path)
    if args.head_forms is None:  # a reproducible run exports reproducibly
        args.head_forms = "fixed" if data.deterministic else "timed"
    input_size = input_size_of(model)
    print(f"exporting {model_path} ({model.name}, {input_size[0]}x{input_size[1]}) to {out}")
    # Calibration, the depth scale and the parity report read these splits' files.
    train_index = index_dataset(data, train_split)
    val_index = None if args.no_parity else index_dataset(data, val_split)
    with naming_bad_files(*filter(None, [train_index, val_index])):
        result = export_run.export_model(export_run.ExportOptions(**export_options(args)), model, model_path, data,
                                         train_split, train_index, loss, out)
        if args.no_parity:
            return 0
        with export_run.timed_step("parity report"):
            failed = parity.write_parity(parity.ParityOptions(**parity_options(args)), model, model_path, data,
                                         val_index, result, input_size, out)
    for line in failed:
        print(f"parity breach: {line}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(run(main))
