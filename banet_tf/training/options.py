"""Command-line flags and config files of `training/fit.py`, mapped onto the config dataclasses.

Precedence, lowest first: the defaults (the paper's recipe for a real dataset,
or the embedded sample's quick recipe), then `--config FILE` (JSON or YAML
with `data`, `model` and `train` sections), then the flags given.
"""

from __future__ import annotations

import argparse
import os

from banet_tf.commands import prog
from banet_tf.config import (
    BACKBONES,
    DATASETS,
    MIXED_PRECISION,
    STRATEGIES,
    VARIANTS,
    DataConfig,
    ModelConfig,
    TrainConfig,
    from_dict,
    parse_input_size,
)
from banet_tf.errors import ConfigError, MissingFileError
from banet_tf.textfiles import parse_json, parse_yaml, read_text

SAMPLE_ROOT = os.path.join("data", "sample_kitti")
SAMPLE_COUNT = 200

# (flag, section, field, type, help). Every flag maps onto one config field.
FLAGS = (
    ("--dataset", "data", "dataset", str, f"dataset layout: {', '.join(DATASETS)} (default kitti)"),
    ("--data-root", "data", "data_root", str,
     "dataset folder; without it, the embedded KITTI-layout sample (written to data/sample_kitti on first use)"),
    ("--split", "data", "split", str, "training split (default train)"),
    ("--val-split", "train", "val_split", str,
     "split evaluated after each epoch (default: KITTI val_selection, the sample's val, DIODE val)"),
    ("--scene-type", "data", "scene_type", str, "DIODE scene type: indoors, outdoor or all (default all)"),
    ("--skip-bad", "data", "skip_bad", "flag", "skip bad samples (listed in the run folder) instead of failing"),
    ("--deterministic", "data", "deterministic", "flag",
     "reproducible runs: fixed element order and deterministic ops (slower; on for the sample)"),
    ("--validation", "data", "validation", str,
     "dataset validation: headers (PNG headers and trailers, raw .npy depth; the default, seconds for a "
     "KITTI-size split) or full (decode every file)"),
    ("--raw-root", "data", "raw_root", str, "KITTI raw drives, if not under --data-root"),
    ("--annotated-root", "data", "annotated_root", str, "KITTI data_depth_annotated, if not under --data-root"),
    ("--crop-size", "data", "crop_size", "size", "full-resolution random crop HxW, or 'none' (KITTI 352x1216)"),
    ("--downsample", "data", "downsample", int, "input half-sampling factor (2 in the paper)"),
    ("--variant", "model", "variant", str, f"BANet variant: {', '.join(VARIANTS)} (default full)"),
    ("--backbone", "model", "backbone", str,
     f"backbone: {', '.join(BACKBONES)} (default densenet161; mobilenet_v2 for the sample)"),
    ("--backbone-weights", "model", "backbone_weights", str,
     "backbone weights: 'imagenet' (keras.applications download) or a .weights.h5 file, e.g. DenseNet161's from "
     "python -m banet_tf.weights.convert_torchvision (default: random)"),
    ("--input-size", "model", "input_size", "size",
     "network input HxW, multiples of 32 (KITTI 192x608, DIODE 384x512)"),
    ("--max-depth", "model", "max_depth_m", float,
     "metres of a sigmoid output of 1 (KITTI 80; DIODE 50 indoors, 300 else)"),
    ("--epochs", "train", "epochs", int, "training epochs (paper: 50)"),
    ("--steps-per-epoch", "train", "steps_per_epoch", int, "steps per epoch (default: one pass over the split)"),
    ("--batch-size", "train", "batch_size", int, "global batch size over all replicas (paper: 32)"),
    ("--learning-rate", "train", "learning_rate", float, "Adam's initial learning rate (paper: 1e-4)"),
    ("--loss", "train", "loss", str, "silog or l1 (default: silog on KITTI and csv, l1 on DIODE)"),
    ("--out", "train", "out_dir", str, "folder of run folders (default runs)"),
    ("--name", "train", "name", str, "run name, the run folder's name (default <dataset>_<variant>_<backbone>; "
     "a default name taken by an earlier run gets _2, _3, ...)"),
    ("--resume", "train", "resume", "flag",
     "continue the run folder's last checkpoint (same settings; with the default name, the newest run of it)"),
    ("--checkpoint-every-steps", "train", "checkpoint_every_steps", int,
     "also checkpoint every N steps (default: per epoch)"),
    ("--max-val-samples", "train", "max_val_samples", int, "evaluate on the first N validation samples only"),
    ("--seed", "train", "seed", int, "seed of weights, data order and augmentation (default 0)"),
    ("--mixed-precision", "train", "mixed_precision", str, f"{', '.join(MIXED_PRECISION)} (default float32)"),
    ("--batchnorm-momentum", "train", "batchnorm_momentum", float,
     "momentum of every BN layer's moving statistics (default: the backbone's; 0.9 for the sample)"),
    ("--no-sync-batchnorm", "train", "sync_batchnorm", "off",
     "with several replicas, normalise each replica's batch alone (default: global-batch BN statistics)"),
    ("--strategy", "train", "strategy", str,
     f"{', '.join(STRATEGIES)}: auto = multi_worker under a TF_CONFIG cluster, mirrored with several GPUs, "
     "else default"),
)


def defaults(dataset: str, sample: bool, scene_type: str = "all") -> dict[str, dict]:
    """The recipe a run starts from: the paper's on real data, a quick one on the embedded sample."""
    if sample:
        # Quarter resolution (88x304 padded to 96x320) so that the CPU run fits in minutes.
        return {
            "data": {"dataset": "kitti", "data_root": SAMPLE_ROOT, "crop_size": (352, 1216), "downsample": 4,
                     "max_depth_m": 80.0, "deterministic": True},
            "model": {"variant": "full", "backbone": "mobilenet_v2", "input_size": (96, 320), "max_depth_m": 80.0},
            "train": {"epochs": 6, "batch_size": 8, "learning_rate": 1e-3, "min_learning_rate": 1e-5,
                      "plateau_patience": 5, "loss": "silog", "val_split": "val",
                      "batchnorm_momentum": 0.9},
        }
    paper_train = {"epochs": 50, "batch_size": 32, "learning_rate": 1e-4, "min_learning_rate": 1e-5,
                   "plateau_patience": 10, "plateau_factor": 0.1, "weight_decay": 0.0}
    if dataset == "diode":
        max_depth = 50.0 if scene_type == "indoors" else 300.0
        return {
            "data": {"dataset": "diode", "crop_size": None, "downsample": 2, "max_depth_m": max_depth},
            "model": {"backbone": "densenet161", "input_size": (384, 512), "max_depth_m": max_depth},
            "train": {**paper_train, "loss": "l1", "val_split": "val"},
        }
    if dataset == "csv":
        return {
            "data": {"dataset": "csv", "crop_size": None, "downsample": 2, "max_depth_m": 80.0},
            "model": {"backbone": "densenet161", "input_size": (192, 608), "max_depth_m": 80.0},
            "train": {**paper_train, "loss": "silog", "val_split": "val"},
        }
    return {
        "data": {"dataset": "kitti", "crop_size": (352, 1216), "downsample": 2, "max_depth_m": 80.0},
        "model": {"backbone": "densenet161", "input_size": (192, 608), "max_depth_m": 80.0},
        "train": {**paper_train, "loss": "silog", "val_split": "val_selection"},
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog("python training/fit.py"),
        description="Train a BANet depth estimator. With no arguments: a short CPU run of BANet-Full "
        "(mobilenet_v2, random init) on the embedded KITTI-layout sample. With --data-root: the paper's "
        "recipe (Adam 1e-4, 50 epochs, batch 32, plateau x0.1 after 10 epochs down to 1e-5; SILog on KITTI, "
        "L1 on DIODE). Writes runs/<name>/ with config.json, checkpoints, best.keras, TensorBoard logs and "
        "metrics.json.",
    )
    parser.add_argument("--config", help="JSON or YAML file with data/model/train sections, e.g. a paper recipe "
                        "configs/kitti_full.yaml (one per table row); needs --data-root or data.data_root; "
                        "flags override it")
    for flag, _, _, kind, text in FLAGS:
        if kind == "flag":
            parser.add_argument(flag, action="store_true", default=None, help=text)
        elif kind == "off":
            parser.add_argument(flag, action="store_false", default=None, help=text)
        else:
            parser.add_argument(flag, type=str if kind == "size" else kind, default=None, help=text)
    return parser


def read_config_file(path: str, _seen: tuple[str, ...] = ()) -> dict:
    """The `data`, `model` and `train` sections of a JSON or YAML config file.

    A file may name another as its `base` (a path relative to the file): the
    base's sections come first and the file's own values override them, key
    by key, so a table's recipes share one file per dataset (`configs/base/`).
    """
    if not os.path.isfile(path):
        raise MissingFileError(f"config file not found: {path}" + (f" (the base of {_seen[-1]})" if _seen else ""))
    if os.path.realpath(path) in map(os.path.realpath, _seen):
        raise ConfigError(f"{path}: its bases form a cycle: {' -> '.join([*_seen, path])}")
    text = read_text(path)
    if path.endswith((".yaml", ".yml")):
        values = parse_yaml(text, path)
        values = {} if values is None else values
    else:
        values = parse_json(text, path)
    if not isinstance(values, dict) or set(values) - {"base", "data", "model", "train"}:
        raise ConfigError(f"{path}: expected a mapping with 'data', 'model' and 'train' sections (and an optional "
                          f"'base'); got keys {sorted(values) if isinstance(values, dict) else type(values).__name__}")
    for section in ("data", "model", "train"):
        if not isinstance(values.get(section, {}), dict):
            raise ConfigError(f"{path}: section {section!r} must be a mapping, got {values[section]!r}")
    base = values.pop("base", None)
    if base is None:
        return values
    if not isinstance(base, str):
        raise ConfigError(f"{path}: 'base' must be a path to another config file, got {base!r}")
    inherited = read_config_file(os.path.join(os.path.dirname(path), base), (*_seen, path))
    return {section: {**inherited.get(section, {}), **values.get(section, {})}
            for section in ("data", "model", "train") if section in inherited or section in values}


def resolve(argv=None) -> tuple[DataConfig, ModelConfig, TrainConfig, bool]:
    """Parses flags into the three configs. Returns them and whether the run uses the embedded sample."""
    parser = build_parser()
    args = parser.parse_args(argv)
    given = {"data": {}, "model": {}, "train": {}}
    for flag, section, field, kind, _ in FLAGS:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None:
            continue
        if kind == "size":
            value = None if value.lower() == "none" else parse_input_size(value)
        given[section][field] = value
    file_values = read_config_file(args.config) if args.config else {}
    merged = {s: {**file_values.get(s, {}), **given[s]} for s in given}
    dataset = merged["data"].get("dataset", "kitti")
    if args.config and "data_root" not in merged["data"]:
        # A recipe file is for a real dataset: never run it on the embedded sample by accident.
        parser.error(f"{args.config} sets no data.data_root: pass --data-root DIR, the {dataset} dataset folder")
    sample = "data_root" not in merged["data"] and dataset == "kitti"
    if "data_root" not in merged["data"] and dataset != "kitti":
        parser.error(f"--data-root is required for --dataset {dataset}")
    base = defaults(dataset, sample, merged["data"].get("scene_type", "all"))
    sections = {s: {**base[s], **merged[s]} for s in base}
    # The model's output range and the data's valid range are one setting unless set apart.
    if "max_depth_m" in merged["model"] and "max_depth_m" not in merged["data"]:
        sections["data"]["max_depth_m"] = sections["model"]["max_depth_m"]
    sections["data"]["input_size"] = sections["model"]["input_size"]
    sections["data"]["seed"] = sections["train"].get("seed", 0)
    try:
        data = from_dict(DataConfig, sections["data"])
        model = from_dict(ModelConfig, sections["model"])
        train = from_dict(TrainConfig, sections["train"])
    except ValueError as error:
        parser.error((f"{args.config} (with the flags): " if args.config else "") + str(error))
    return data, model, train, sample
