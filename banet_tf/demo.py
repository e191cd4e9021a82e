"""Build (or load) a BANet model and run it on one image, end to end.

    python -m banet_tf.demo [--image PHOTO.png] [--model FILE.keras] [--out runs/demo]

With no arguments it builds BANet-Full on `mobilenet_v2` with random weights
at 192x608 and runs it on the real Middlebury 2014 "Motorcycle" photo that
scikit-image ships. It writes the input, the depth map (uint16 PNG x256 and
.npy in metres), a colour-mapped depth PNG with a legend in metres, and
`summary.json` (configuration, parameters, MACs, latency).

TensorFlow and the model load inside `main`, once the arguments are checked, so that `--help` and argument
errors are immediate.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from banet_tf import errors, fileio
from banet_tf.config import BACKBONES, VARIANTS, ModelConfig, parse_input_size
from banet_tf.runtime import imaging


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m banet_tf.demo",
        description="Run a BANet depth estimator on one image and write the depth map. Without "
        "--model the network is built with random (or ImageNet backbone) weights: the output then "
        "shows the pipeline working, not a trained prediction.",
    )
    parser.add_argument(
        "--image",
        help="RGB image file (PNG/JPEG/...); default: the Middlebury 2014 Motorcycle scene shipped by scikit-image",
    )
    parser.add_argument("--model", help="a trained .keras model; overrides the model flags below")
    parser.add_argument("--variant", default="full", choices=VARIANTS, help="BANet variant (default: full)")
    parser.add_argument(
        "--backbone", default="mobilenet_v2", choices=BACKBONES, help="backbone network (default: mobilenet_v2)"
    )
    parser.add_argument(
        "--input-size", default="192x608", help="network input HxW, multiples of 32 (default: 192x608)"
    )
    parser.add_argument(
        "--max-depth", type=float, default=80.0, help="depth in metres of a sigmoid output of 1 (default: 80)"
    )
    parser.add_argument(
        "--backbone-weights",
        default=None,
        help="'imagenet' (keras.applications download) or a backbone .weights.h5 file; default: random init",
    )
    parser.add_argument(
        "--runs", type=int, default=5, help="timed forward passes after one warm-up (default: 5)"
    )
    parser.add_argument("--out", default=os.path.join("runs", "demo"), help="output folder (default: runs/demo)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"--runs must be >= 1. Received: --runs={args.runs}")
    if args.model is None:
        try:
            args.config = ModelConfig(
                variant=args.variant,
                backbone=args.backbone,
                input_size=parse_input_size(args.input_size),
                max_depth_m=args.max_depth,
                backbone_weights=args.backbone_weights,
            )
        except ValueError as error:
            parser.error(str(error))
    return args


def run(args) -> dict:
    """Runs the demo that `parse_args` describes and returns its summary."""
    import tensorflow as tf

    from banet_tf.models.estimator import build_banet_from_config, load_model
    from banet_tf.summary import summarize

    if args.model and not os.path.isfile(args.model):
        raise errors.MissingFileError(f"Model file not found: {args.model}")
    if args.image:
        rgb = imaging.read_rgb(args.image)
        image_name = args.image
    else:
        from banet_tf.data.middlebury import load_motorcycle

        rgb, _ = load_motorcycle()
        image_name = "skimage.data.stereo_motorcycle (Middlebury 2014 Motorcycle, left view)"

    if args.model:
        model = load_model(args.model)
        weights = f"trained ({args.model})"
    else:
        print(f"Building {args.config.variant} BANet on {args.config.backbone} at "
              f"{args.config.input_size[0]}x{args.config.input_size[1]} ...", flush=True)
        model = build_banet_from_config(args.config)
        weights = "untrained: random init" if args.config.backbone_weights is None else (
            f"untrained head, backbone weights {args.config.backbone_weights}")
    input_size = model.input_size
    network_input, placement = imaging.fit_to_input(rgb, input_size)

    predict = tf.function(lambda x: model(x, training=False), reduce_retracing=True, autograph=False)
    batch = tf.constant(network_input[None])
    predict(batch)  # warm-up: tracing and graph optimisation
    latencies = []
    for _ in range(args.runs):
        start = time.perf_counter()
        depth = predict(batch)
        latencies.append((time.perf_counter() - start) * 1000)
    depth = imaging.restore_to_image(depth.numpy()[0], placement)

    os.makedirs(args.out, exist_ok=True)
    imaging.write_image(os.path.join(args.out, "input.png"), rgb[..., ::-1])
    paths = imaging.write_depth_outputs(args.out, "prediction", depth)
    stats = summarize(model)
    summary = {
        "image": image_name,
        "image_size": list(rgb.shape[:2]),
        "model": model.name,
        "weights": weights,
        "input_size": list(input_size),
        "parameters": stats["parameters"],
        "macs": stats["macs"],
        "latency_ms": {"median": float(np.median(latencies)), "runs": args.runs, "device": "cpu"},
        "depth_m": {"min": float(depth.min()), "median": float(np.median(depth)), "max": float(depth.max())},
        "files": {k: os.path.abspath(v) for k, v in paths.items()},
    }
    if args.model is None:
        summary["config"] = args.config.to_dict()
    fileio.write_json(os.path.join(args.out, "summary.json"), summary)
    return summary


def main(argv=None) -> int:
    args = parse_args(argv)
    summary = run(args)
    params = summary["parameters"]["trainable"] / 1e6
    print(f"model      {summary['model']} ({summary['weights']})")
    print(f"image      {summary['image']}, {summary['image_size'][0]}x{summary['image_size'][1]}")
    print(f"params     {params:.2f} M trainable, {summary['macs']['total'] / 1e9:.2f} G MACs per image")
    print(f"latency    {summary['latency_ms']['median']:.1f} ms median of {args.runs} (Keras, CPU)")
    d = summary["depth_m"]
    print(f"depth      {d['min']:.2f} .. {d['max']:.2f} m, median {d['median']:.2f} m")
    print(f"wrote      {os.path.abspath(args.out)}/ (input.png, prediction_depth.png/.npy, "
          "prediction_depth_color.png, summary.json)")
    return 0


if __name__ == "__main__":
    sys.exit(errors.run(main))
