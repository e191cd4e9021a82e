"""`python -m banet_tf.deploy.qat`: calibrate, fine-tune and convert one run's model (see the package)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from banet_tf import fileio
from banet_tf.config import DataConfig, from_dict
from banet_tf.data.pipeline import build_dataset, naming_bad_files
from banet_tf.data.registry import index_dataset
from banet_tf.deploy import fold, input_grid, qat_options
from banet_tf.deploy.forms import set_layer_forms
from banet_tf.deploy.qat import rewrite
from banet_tf.deploy.qat.convert import convert_qat
from banet_tf.deploy.qat.schemes import quantize_model
from banet_tf.deploy.qat.tuning import align_input_grid, difference_from_float, fine_tune, initialise_ranges, range_pins
from banet_tf.determinism import enable_determinism
from banet_tf.errors import run
from banet_tf.losses import get_loss
from banet_tf.models.estimator import load_model


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m banet_tf.deploy.qat", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, help="the trained .keras model")
    parser.add_argument("--data", required=True, help="the run's data config as JSON (config.json's \"data\")")
    parser.add_argument("--split", required=True, help="split to fine-tune and calibrate on (the run's training split)")
    parser.add_argument("--out", required=True, help="the .tflite to write (atomically)")
    parser.add_argument("--report", help="also write the step losses and timings here as JSON")
    parser.add_argument("--loss", choices=("silog", "l1"), default="silog", help="training loss (the run's)")
    parser.add_argument("--variance-focus", type=float, default=0.85, help="SILog's lambda (the run's)")
    qat_options.add_arguments(parser)
    parser.add_argument("--float-layers", help="regular expression of the layer names to keep float, as the "
                             "post-training int8 export's float-layer selection did (default: the float tail only)")
    parser.add_argument("--forms", help="JSON object {layer name: {attribute: value}}: the head's forms (the "
                             "attention's, the fusion's and the stage convolutions' blocks) that the post-training "
                             "int8 export kept (banet_tf.deploy.forms.qat_forms; default: the layers' own)")
    parser.add_argument("--calibration-samples", type=int, default=16,
                        help="images whose float ranges start the fake-quantizers (default 16)")
    parser.add_argument("--held-out-samples", type=int, default=16,
                        help="training images after the calibration ones on which the fine-tuned model is compared "
                             "with the calibrated one, against the float model; the closer is converted (default 16)")
    args = parser.parse_args(argv)
    qat_options.check(parser, args)
    for name in ("calibration_samples", "held_out_samples"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not os.path.isfile(args.model):
        parser.error(f"model file not found: {args.model}")
    try:
        args.data = json.loads(args.data)
    except json.JSONDecodeError as error:
        parser.error(f"--data is not JSON ({error}): {args.data[:200]!r}")
    if not isinstance(args.data, dict):
        parser.error(f"--data must be a JSON object of DataConfig fields, got {type(args.data).__name__}")
    try:
        args.forms = json.loads(args.forms) if args.forms else {}
    except json.JSONDecodeError as error:
        parser.error(f"--forms is not JSON ({error}): {args.forms[:200]!r}")
    if not isinstance(args.forms, dict) or not all(isinstance(v, dict) for v in args.forms.values()):
        parser.error(f"--forms must be a JSON object of {{layer name: {{attribute: value}}}}, got {args.forms!r}")
    return args


def rebuild(model, layer_forms: dict):
    """`(tf_keras model, fold report)`: the Keras 3 `model` in the post-training int8 export's head, rebuilt.

    The head's layers take `layer_forms` (`--forms`, `forms.qat_forms` of
    int8's choice) and the output BNs are folded, as the int8 export does;
    the rebuild takes the folds into its weights (`rewrite._folded`).
    """
    set_layer_forms(model, layer_forms)
    if layer_forms:
        kept = sorted({json.dumps(form, sort_keys=True) for form in layer_forms.values()})
        print(f"head forms of the int8 export: {'; '.join(kept)} ({', '.join(layer_forms)})", flush=True)
    folded = fold.fold_output_batchnorms(model)
    print(f"output BNs, {fold.describe(folded)}", flush=True)
    return rewrite.to_tf_keras(model, affine=True), folded


def _rebuild(args, index, data):
    """The run's model rebuilt in tf_keras, its input size, the calibration images and the rebuild's report."""
    model = load_model(args.model)
    tk_model, folded = rebuild(model, args.forms)
    calibration = [np.asarray(b["image"], np.float32)
                   for b in build_dataset(index.head(args.calibration_samples), data, "calibration", 1)]
    gap = rewrite.max_difference(model, tk_model, calibration[0])
    print(f"tf_keras rebuild of {model.name}: {len(tk_model.layers)} layers, max |depth difference| "
          f"{gap:.2e} m against Keras 3", flush=True)
    return tk_model, model.input_size, calibration, {"keras3_tf_keras_max_diff_m": gap, "output_batchnorms": folded}


def _tune(args, qat_model, tk_model, index, data, calibration, fixed_ranges=()) -> dict:
    """Fine-tunes `qat_model`, keeping the fine-tune only if it brings the model closer to the float model.

    "Closer" is judged on images other than those that set the ranges (the
    calibration images come first in the training split, these next).

    Raises:
        FloatingPointError: the loss became NaN or inf.
    """
    held_out = [np.asarray(b["image"], np.float32) for b in build_dataset(
        index.head(args.calibration_samples + args.held_out_samples), data, "calibration", 1)][
        args.calibration_samples:] or calibration
    start_weights = qat_model.get_weights()
    trainable = [(variable, variable.numpy()) for variable in qat_model.trainable_variables]
    difference = difference_from_float(qat_model, tk_model)
    before = difference(held_out)
    start = time.perf_counter()
    losses = fine_tune(qat_model, build_dataset(index, data, "train", args.batch_size, repeat=None),
                       get_loss(args.loss, args.variance_focus), args.steps, args.learning_rate,
                       teacher=tk_model if args.target == "float" else None, fixed_ranges=fixed_ranges)
    train_s = time.perf_counter() - start
    # What the fine-tune moved, of what it trains (the ranges, the BN statistics and tfmot's own state
    # are not trained).
    changes = [float(np.max(np.abs(variable.numpy() - start), initial=0.0)) for variable, start in trainable]
    after = difference(held_out)
    kept = after <= before
    if not kept:
        qat_model.set_weights(start_weights)
    which = "held-out" if held_out is not calibration else "calibration (the split has no others)"
    print(f"median relative difference from the float model on {len(held_out)} {which} images: "
          f"{100 * before:.2f} % before the fine-tune, {100 * after:.2f} % after; "
          f"{'the fine-tuned' if kept else 'the calibrated (not fine-tuned)'} model is converted", flush=True)
    return {"losses": losses, "train_s": round(train_s, 1), "held_out_images": len(held_out),
            "difference_from_float": {"before": before, "after": after}, "fine_tune_kept": kept,
            "weights_changed": {"trainable_variables": len(changes), "changed": sum(c > 0 for c in changes),
                                "max_abs_change": max(changes, default=0.0)}}


def main(argv=None) -> int:
    args = parse_args(argv)

    data = from_dict(DataConfig, args.data)
    if data.deterministic:  # a reproducible run's fine-tune reproduces too (`banet_tf.determinism`)
        enable_determinism()
    index = index_dataset(data, args.split, progress=False)
    with naming_bad_files(index):
        tk_model, input_size, calibration, report = _rebuild(args, index, data)
        qat_model = quantize_model(tk_model, args.float_layers)
        report["ranges_initialised"] = initialise_ranges(tk_model, qat_model, calibration)
        print(f"fake-quantized: {report['ranges_initialised']} activation ranges set from {len(calibration)} "
              "calibration images", flush=True)
        grid = align_input_grid(tk_model, qat_model)
        report["input_grid"] = None if grid is None else {k: v for k, v in grid.items() if k != "range_variables"}
        print(input_grid.describe(report["input_grid"]), flush=True)
        pins = range_pins(qat_model) if args.ranges == "calibrated" else grid["range_variables"] if grid else ()
        try:
            report.update(_tune(args, qat_model, tk_model, index, data, calibration, pins))
        except FloatingPointError as error:
            print(f"error: {error}; nothing written", file=sys.stderr)
            return 3
    print("converting to int8 ...", flush=True)
    content = convert_qat(qat_model, input_size)
    fileio.write_bytes(args.out, content)
    print(f"wrote {args.out} ({len(content) / 1e6:.2f} MB)")
    if args.report:
        fileio.write_json(args.report, {"model": os.path.abspath(args.model), "steps": args.steps,
                                        "batch_size": args.batch_size, "learning_rate": args.learning_rate,
                                        "target": args.target, "ranges": args.ranges,
                                        "float_layers": args.float_layers, "forms": args.forms, **report})
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
