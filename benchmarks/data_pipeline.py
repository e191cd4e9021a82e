"""Samples/s of the tf.data training pipeline against a naive per-sample Python loop.

    python benchmarks/data_pipeline.py [--data-root data/sample_kitti] [--out runs/bench/data_pipeline.json]

Both do the same work, in the same order, on the sample KITTI train split:
decode the RGB and the 16-bit depth PNG, random 352x1216 crop, half-sampling
(valid-aware for depth), random flip and colour jitter. The naive loop uses cv2 in one Python
process; the pipeline is `banet_tf.data.pipeline.build_dataset`. Writes both
rates and their ratio to JSON. A benchmark, not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf import fileio  # noqa: E402
from banet_tf.config import DataConfig  # noqa: E402
from banet_tf.data.registry import index_dataset  # noqa: E402
from banet_tf.data.sample import write_kitti_sample  # noqa: E402
from banet_tf.errors import run  # noqa: E402


def naive_loop(index, config: DataConfig, rng: np.random.Generator) -> int:
    """The straightforward loader: one sample after another with cv2 and numpy."""
    ch, cw = config.crop_size
    for sample in index.samples:
        image = cv2.cvtColor(cv2.imread(sample.image, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(np.float32)
        depth = cv2.imread(sample.depth, cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
        top = rng.integers(0, image.shape[0] - ch + 1)
        left = rng.integers(0, image.shape[1] - cw + 1)
        image, depth = image[top : top + ch, left : left + cw], depth[top : top + ch, left : left + cw]
        # Half-sample first, then flip and jitter, in the pipeline's order.
        image = cv2.resize(image, (cw // 2, ch // 2), interpolation=cv2.INTER_AREA)
        valid = (depth > 0).astype(np.float32)
        count = cv2.resize(valid, (cw // 2, ch // 2), interpolation=cv2.INTER_AREA)
        total = cv2.resize(depth * valid, (cw // 2, ch // 2), interpolation=cv2.INTER_AREA)
        depth = np.where(count > 0, total / np.maximum(count, 1e-12), 0)
        if rng.random() < 0.5:
            image, depth = image[:, ::-1], depth[:, ::-1]
        image = image * rng.uniform(1 - config.brightness, 1 + config.brightness)
        mean = image.mean()
        image = (image - mean) * rng.uniform(1 - config.contrast, 1 + config.contrast) + mean
        hsv = cv2.cvtColor(np.clip(image / 255.0, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)
        hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * rng.uniform(-config.hue, config.hue), 360.0)
        hsv[..., 1] *= rng.uniform(1 - config.saturation, 1 + config.saturation)
        image = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
    return len(index.samples)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-root", default=os.path.join("data", "sample_kitti"),
                        help="KITTI-layout dataset; written with the sample generator if missing")
    parser.add_argument("--count", type=int, default=200, help="samples to generate when writing the sample")
    parser.add_argument("--batch-size", type=int, default=8, help="pipeline batch size (default 8)")
    parser.add_argument("--epochs", type=int, default=3, help="timed passes over the split for each loader")
    parser.add_argument("--out", default=os.path.join("runs", "bench", "data_pipeline.json"), help="JSON result")
    args = parser.parse_args(argv)

    if not os.path.isdir(os.path.join(args.data_root, "data_depth_annotated")):
        print(f"writing the sample KITTI dataset to {args.data_root} ...", flush=True)
        write_kitti_sample(args.data_root, args.count)
    config = DataConfig(dataset="kitti", data_root=args.data_root, split="train")
    index = index_dataset(config)

    from banet_tf.data.pipeline import build_dataset

    rng = np.random.default_rng(0)
    naive_loop(index, config, rng)  # warm the file cache the same way for both
    start = time.perf_counter()
    n_naive = sum(naive_loop(index, config, rng) for _ in range(args.epochs))
    naive_rate = n_naive / (time.perf_counter() - start)

    dataset = build_dataset(index, config, "train", batch_size=args.batch_size, repeat=args.epochs + 1)
    iterator = iter(dataset)
    steps_per_epoch = len(index) // args.batch_size
    for _ in range(steps_per_epoch):  # warm-up epoch: tracing, thread pools
        next(iterator)
    start = time.perf_counter()
    n_pipeline = 0
    for _ in range(steps_per_epoch * args.epochs):
        n_pipeline += int(next(iterator)["image"].shape[0])
    pipeline_rate = n_pipeline / (time.perf_counter() - start)

    result = {
        "dataset": args.data_root,
        "samples": len(index),
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "naive_samples_per_s": round(naive_rate, 1),
        "pipeline_samples_per_s": round(pipeline_rate, 1),
        "ratio": round(pipeline_rate / naive_rate, 2),
        "cpus": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
    }
    fileio.write_json(args.out, result)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
