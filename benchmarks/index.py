"""How fast a KITTI-size split is indexed: the first look, and the second one from the index cache.

    python benchmarks/index.py --samples 86000 [--out runs/bench/index.json]

Builds a KITTI-layout tree of `--samples` training samples in a temporary
folder (deleted afterwards, never committed): the sample dataset's RGB and
16-bit depth PNGs, hard-linked (copied where links are refused) under the real
layout's names, in drives of `--frames-per-drive` frames on both cameras,
with each date's `calib_cam_to_cam.txt`. Then it times `index_dataset` on
the train split twice, with an empty index cache and with the cache the first
look wrote, and writes both rates, and the time from a cached index's
start to the first training batch (the index, the constant baseline's median,
the `tf.data` pipeline). With `--full-samples N` it also times the
full decode (`--validation full`) on the first N samples, for comparison.
The files were just written, so they are in the page cache: on a cold disk
the first look also waits for the disk. A benchmark, not a test: nothing is
asserted.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf import fileio  # noqa: E402
from banet_tf.config import DataConfig  # noqa: E402
from banet_tf.data.registry import index_dataset  # noqa: E402
from banet_tf.data.sample import write_kitti_sample  # noqa: E402
from banet_tf.errors import run  # noqa: E402

DATE = "2011_09_26"


def _link(source: str, target: str) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def build_tree(root: str, samples: int, frames_per_drive: int, progress=print) -> int:
    """A KITTI-layout train split of `samples` samples under `root`, from the sample dataset's files."""
    source = os.path.join(root, "_source")
    write_kitti_sample(source, count=8, seed=0)
    depths = sorted(glob.glob(os.path.join(source, "data_depth_annotated", "train", "*", "proj_depth",
                                           "groundtruth", "image_02", "*.png")))
    pairs = []
    for depth in depths:
        drive = depth.split(os.sep)[-5]
        pairs.append((os.path.join(source, drive[:10], drive, "image_02", "data", os.path.basename(depth)), depth))
    os.makedirs(os.path.join(root, DATE))
    _link(os.path.join(source, pairs[0][1].split(os.sep)[-5][:10], "calib_cam_to_cam.txt"),
          os.path.join(root, DATE, "calib_cam_to_cam.txt"))
    made, drive_number = 0, 1
    start = time.perf_counter()
    while made < samples:
        drive = f"{DATE}_drive_{drive_number:04d}_sync"
        for camera in ("image_02", "image_03"):
            images = os.path.join(root, DATE, drive, camera, "data")
            gts = os.path.join(root, "data_depth_annotated", "train", drive, "proj_depth", "groundtruth", camera)
            os.makedirs(images)
            os.makedirs(gts)
            for frame in range(5, 5 + min(frames_per_drive, samples - made)):
                image, depth = pairs[made % len(pairs)]
                _link(image, os.path.join(images, f"{frame:010d}.png"))
                _link(depth, os.path.join(gts, f"{frame:010d}.png"))
                made += 1
            if made >= samples:
                break
        drive_number += 1
        progress(f"\rbuilding the tree: {made}/{samples} samples ({time.perf_counter() - start:.0f} s)", end="")
    progress("")
    return made


def timed_index(config: DataConfig) -> tuple[float, int]:
    start = time.perf_counter()
    index = index_dataset(config, progress=True)
    return time.perf_counter() - start, len(index)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=86000, help="training samples in the tree (default 86000)")
    parser.add_argument("--frames-per-drive", type=int, default=1000,
                        help="frames of each drive and camera (default 1000)")
    parser.add_argument("--full-samples", type=int, default=0,
                        help="also time the full decode on the first N samples (default 0: not timed)")
    parser.add_argument("--workdir", default=None, help="where to build the tree (default: a temporary folder)")
    parser.add_argument("--out", default=os.path.join("runs", "bench", "index.json"), help="JSON result")
    args = parser.parse_args(argv)
    for name in ("samples", "frames_per_drive"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")

    work = tempfile.mkdtemp(prefix="banet_index_bench_", dir=args.workdir)
    try:
        tree = os.path.join(work, "kitti")
        made = build_tree(tree, args.samples, args.frames_per_drive, progress=lambda *a, **k: print(
            *a, **k, file=sys.stderr, flush=True))
        os.environ["BANET_CACHE_DIR"] = os.path.join(work, "cache")
        os.environ.pop("BANET_INDEX_CACHE", None)
        # The cache re-checks files modified within 2 s of its writing (index_cache.RACY_NS): wait that out.
        time.sleep(2.5)
        config = DataConfig(dataset="kitti", data_root=tree, split="train")
        first_s, count = timed_index(config)
        second_s, _ = timed_index(config)
        # What a run does with the data before its first step: the index (cached now), the constant
        # baseline's median over 500 depth maps, the pipeline and its first batch.
        from banet_tf.data.pipeline import build_dataset
        from banet_tf.training.evaluation import median_depth

        start = time.perf_counter()
        index = index_dataset(config, progress=False)
        median_depth(index)
        next(iter(build_dataset(index, config, "train", batch_size=4)))
        to_first_batch_s = time.perf_counter() - start
        result = {
            "samples": count,
            "validation": config.validation,
            "first_index_s": round(first_s, 2),
            "first_samples_per_s": round(count / first_s, 1),
            "second_index_s": round(second_s, 2),
            "second_samples_per_s": round(count / second_s, 1),
            "cached_index_to_first_batch_s": round(to_first_batch_s, 2),
            "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
        }
        if args.full_samples:
            from banet_tf.data.index import validate
            from banet_tf.data.kitti import _annotated

            candidates, _, folder = _annotated(tree, os.path.join(tree, "data_depth_annotated"), "train",
                                               ("image_02", "image_03"), 80.0)
            subset = candidates[: args.full_samples]
            start = time.perf_counter()
            validate("kitti", "train", folder, subset, [], "full", cache=False)
            result["full_samples"] = len(subset)
            result["full_samples_per_s"] = round(len(subset) / (time.perf_counter() - start), 1)
        if count != made:
            raise RuntimeError(f"the index found {count} samples in a tree of {made}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    fileio.write_json(args.out, result)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
