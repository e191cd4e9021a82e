"""Validate a dataset on disk the way one checks a download.

    python -m banet_tf.data.check --dataset kitti --data-root /data/kitti [--split val] [--json]

For each split: the sample count, image and depth sizes, ground-truth density
and depth range, and every bad sample with its file and reason. Every file is
decoded (`--validation full`). Exits 1 when any sample is bad, 2 when the
dataset cannot be read at all, 0 otherwise. No TensorFlow is loaded.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys

from banet_tf.commands import prog
from banet_tf.config import DATASETS, DataConfig
from banet_tf.data import diode, kitti
from banet_tf.data.index import DatasetError, DatasetFileError, DatasetIndex
from banet_tf.data.registry import index_dataset
from banet_tf.errors import run


def default_splits(dataset: str, data_root: str) -> list[str]:
    if dataset == "kitti":
        return list(kitti.SPLITS)
    if dataset == "diode":
        return list(diode.SPLITS)
    if data_root.lower().endswith(".csv"):
        return [os.path.splitext(os.path.basename(data_root))[0]]
    if not os.path.isdir(data_root):
        raise DatasetError(f"csv: data root not found: {data_root}")
    return sorted(f[:-4] for f in os.listdir(data_root) if f.endswith(".csv"))


def split_report(index: DatasetIndex) -> dict:
    """Counts, sizes, density and depth range of one indexed split."""
    sizes = collections.Counter(f"{s.image_size[0]}x{s.image_size[1]}" for s in index.stats)
    depth_sizes = collections.Counter(
        f"{s.depth_size[0]}x{s.depth_size[1]}" for s in index.stats if s.depth_size is not None)
    densities = [s.density for s in index.stats if s.density is not None]
    lows = [s.depth_min_m for s in index.stats if s.depth_min_m is not None]
    highs = [s.depth_max_m for s in index.stats if s.depth_max_m is not None]
    report = {
        "samples": len(index.samples),
        "bad": len(index.bad),
        "root": index.root,
        "image_sizes": dict(sizes),
        "depth_sizes": dict(depth_sizes),
    }
    if densities:
        report["gt_density"] = {"mean": sum(densities) / len(densities), "min": min(densities), "max": max(densities)}
    if lows:
        report["depth_m"] = {"min": min(lows), "max": max(highs)}
    return report


def check(config: DataConfig, splits: list[str], required: bool) -> dict:
    """Indexes each split with every file decoded, keeping bad samples as findings."""
    result = {"dataset": config.dataset, "data_root": os.path.abspath(config.data_root), "splits": {}, "bad": [],
              "absent": []}
    for split in splits:
        try:
            index = index_dataset(config, split)
        except DatasetFileError:
            raise  # a malformed file, not an absent split
        except DatasetError as error:
            if required:
                raise
            result["absent"].append({"split": split, "reason": str(error)})
            continue
        result["splits"][index.split] = split_report(index)
        result["bad"].extend({"split": index.split, "file": b.file, "reason": b.reason} for b in index.bad)
    if not result["splits"]:
        reasons = "; ".join(a["reason"] for a in result["absent"])
        raise DatasetError(f"{config.dataset}: no split could be read under {config.data_root}: {reasons}")
    return result


def format_report(result: dict) -> str:
    lines = [f"{result['dataset']} at {result['data_root']}"]
    for name, split in result["splits"].items():
        density = split.get("gt_density")
        depth = split.get("depth_m")
        lines.append(
            f"  {name:<16} {split['samples']:>7} samples  images {', '.join(split['image_sizes']) or '-'}"
            + (f"  gt density {100 * density['mean']:.1f} % ({100 * density['min']:.1f}-{100 * density['max']:.1f})"
               if density else "")
            + (f"  depth {depth['min']:.2f}-{depth['max']:.2f} m" if depth else "")
            + (f"  {split['bad']} bad" if split["bad"] else "")
        )
    for absent in result["absent"]:
        lines.append(f"  {absent['split']:<16} absent: {absent['reason']}")
    if result["bad"]:
        lines.append(f"{len(result['bad'])} bad sample(s):")
        lines.extend(f"  {b['file']}: {b['reason']}" for b in result["bad"])
    else:
        lines.append("no bad samples")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=prog("python -m banet_tf.data.check"), description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", required=True, choices=DATASETS, help="dataset layout")
    parser.add_argument("--data-root", required=True,
                        help="dataset folder (kitti: the downloads side by side; diode: holds train/ and val/; "
                             "csv: a .csv file or a folder of <split>.csv)")
    parser.add_argument("--split", action="append",
                        help="split to check, repeatable (default: every split of the layout that exists: "
                             "kitti train, val, val_selection, test; diode train, val; csv every .csv)")
    parser.add_argument("--scene-type", default="all", choices=diode.SCENE_TYPES, help="DIODE scene type (default all)")
    parser.add_argument("--max-depth", type=float, default=80.0,
                        help="ground truth beyond this many metres is invalid (kitti, csv; default 80)")
    parser.add_argument("--validation", default="full", choices=("full", "headers"),
                        help="full: decode every file and measure the depth (default); headers: what training checks "
                             "(PNG headers and trailers, raw .npy depth), much faster")
    parser.add_argument("--raw-root", help="KITTI raw drives, if not under --data-root")
    parser.add_argument("--annotated-root", help="KITTI data_depth_annotated, if not under --data-root")
    parser.add_argument("--selection-root", help="KITTI depth_selection, if not under --data-root")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a report")
    args = parser.parse_args(argv)
    config = DataConfig(
        dataset=args.dataset, data_root=args.data_root, scene_type=args.scene_type, max_depth_m=args.max_depth,
        validation=args.validation, skip_bad=True, raw_root=args.raw_root, annotated_root=args.annotated_root,
        selection_root=args.selection_root,
    )
    try:
        if not os.path.exists(args.data_root):
            raise DatasetError(f"{args.dataset}: data root not found: {args.data_root}")
        splits = args.split or default_splits(args.dataset, args.data_root)
        result = check(config, splits, required=bool(args.split))
    except (DatasetError, ValueError) as error:
        if args.json:
            print(json.dumps({"error": str(error)}))
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2) if args.json else format_report(result))
    return 1 if result["bad"] else 0


if __name__ == "__main__":
    sys.exit(run(main))
