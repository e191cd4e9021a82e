"""Frozen configuration dataclasses, one per concern.

Command-line flags and config files map onto the same fields. Every field is
validated on construction, so a bad value fails at once with a message that
names it, before any model is built or any file is read.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from banet_tf.errors import ConfigError
from banet_tf.models.registry import BACKBONE_SPECS, VARIANT_DIRECTIONS
from banet_tf.textfiles import read_json

VARIANTS = tuple(VARIANT_DIRECTIONS)
BACKBONES = tuple(BACKBONE_SPECS)
# The backbone's coarsest stage has stride 32, so both sides must divide by it.
SIZE_MULTIPLE = 32


def nearest_valid_size(size: int) -> int:
    """Rounds a side length to the nearest positive multiple of 32."""
    return max(SIZE_MULTIPLE, int(round(size / SIZE_MULTIPLE)) * SIZE_MULTIPLE)


def parse_input_size(value: Any) -> tuple[int, int]:
    """Parses `(h, w)`, `[h, w]` or the string `"HxW"` into a tuple of ints."""
    if isinstance(value, str):
        parts = value.lower().replace(",", "x").split("x")
        try:
            value = tuple(int(p) for p in parts)
        except ValueError:
            raise ConfigError(
                f"input_size must look like 'HxW', e.g. '192x608'. Received: input_size={value!r}"
            ) from None
    if (
        not isinstance(value, (tuple, list))
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise ConfigError(
            f"input_size must be two integers (height, width). Received: input_size={value!r}"
        )
    return (int(value[0]), int(value[1]))


def validate_input_size(input_size: Any) -> tuple[int, int]:
    """Checks that both sides are positive multiples of 32, suggesting the nearest valid size."""
    h, w = parse_input_size(input_size)
    if h <= 0 or w <= 0 or h % SIZE_MULTIPLE or w % SIZE_MULTIPLE:
        bad = [
            f"{name} {v}" for name, v in (("height", h), ("width", w)) if v <= 0 or v % SIZE_MULTIPLE
        ]
        raise ConfigError(
            f"input_size must be positive multiples of {SIZE_MULTIPLE}; "
            f"{' and '.join(bad)} {'is' if len(bad) == 1 else 'are'} not. "
            f"Received: input_size=({h}, {w}). Nearest valid size: "
            f"({nearest_valid_size(h)}, {nearest_valid_size(w)})."
        )
    return (h, w)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """What `build_banet` builds.

    Args:
        variant: One of `VARIANTS` (the paper's Section III-A list).
        backbone: One of `BACKBONES`.
        input_size: `(height, width)` of the network input, multiples of 32.
        max_depth_m: Depth in metres that a sigmoid output of 1 maps to.
        backbone_weights: `None` (random init), `"imagenet"` or a path to a
            `.weights.h5` file of the backbone.
    """

    variant: str = "full"
    backbone: str = "densenet161"
    input_size: tuple[int, int] = (192, 608)
    max_depth_m: float = 80.0
    backbone_weights: str | None = None

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ConfigError(
                f"Unknown variant {self.variant!r}. Valid variants: {', '.join(VARIANTS)}."
            )
        if self.backbone not in BACKBONES:
            raise ConfigError(
                f"Unknown backbone {self.backbone!r}. Valid backbones: {', '.join(BACKBONES)}."
            )
        object.__setattr__(self, "input_size", validate_input_size(self.input_size))
        if (
            isinstance(self.max_depth_m, bool)
            or not isinstance(self.max_depth_m, (int, float))
            or not self.max_depth_m > 0
            or self.max_depth_m == float("inf")
        ):
            raise ConfigError(
                f"max_depth must be a finite number > 0 (metres). Received: max_depth={self.max_depth_m!r}"
            )
        object.__setattr__(self, "max_depth_m", float(self.max_depth_m))
        if self.backbone_weights is not None and not isinstance(self.backbone_weights, str):
            raise ConfigError(
                "backbone_weights must be None, 'imagenet' or a path to a .weights.h5 file. "
                f"Received: backbone_weights={self.backbone_weights!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["input_size"] = list(self.input_size)
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(
                f"Unknown model config field(s) {unknown}. Valid fields: {sorted(known)}."
            )
        values = dict(values)
        if "input_size" in values:
            values["input_size"] = parse_input_size(values["input_size"])
        return cls(**values)


DATASETS = ("kitti", "diode", "csv")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What the data pipeline reads and how it prepares samples.

    Args:
        dataset: `"kitti"`, `"diode"` or `"csv"`.
        data_root: Folder holding the dataset (a `.csv` file for csv).
        split: Split to read (KITTI: train, val, val_selection, test; DIODE:
            train, val; csv: the `<split>.csv` name).
        scene_type: DIODE only: indoors, outdoor or all.
        input_size: `(H, W)` network input: the half-sampled image is
            zero-padded to it (KITTI 192x608, DIODE 384x512).
        crop_size: Full-resolution crop before half-sampling, random in
            training and bottom-centred in evaluation (KITTI 352x1216), or None.
        downsample: Half-sampling factor (2 in the paper).
        max_depth_m: Ground truth beyond this is invalid (DIODE sets 50/300 m
            per scene type itself).
        flip: Random horizontal flip in training.
        brightness, contrast, saturation, hue: Colour jitter in training:
            factors drawn from [1 - x, 1 + x] (hue: a shift in [-x, x]).
        shuffle_buffer: Training shuffle buffer (0 = the whole split).
        cache: Keep decoded samples in memory after the first epoch.
        deterministic: Keep element order fixed under parallel decoding.
        seed: Seed of shuffling and augmentation.
        validation: `"headers"` (headers, trailers and raw depth arrays: seconds
            for a KITTI-size split) or `"full"` (every file decoded); see
            `banet_tf.data.index`.
        skip_bad: Skip bad samples (listed) instead of failing.
        raw_root, annotated_root, selection_root: KITTI parts stored elsewhere.
    """

    dataset: str = "kitti"
    data_root: str = ""
    split: str = "train"
    scene_type: str = "all"
    input_size: tuple[int, int] = (192, 608)
    crop_size: tuple[int, int] | None = (352, 1216)
    downsample: int = 2
    max_depth_m: float = 80.0
    flip: bool = True
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.02
    shuffle_buffer: int = 0
    cache: bool = False
    deterministic: bool = False
    seed: int = 0
    validation: str = "headers"
    skip_bad: bool = False
    raw_root: str | None = None
    annotated_root: str | None = None
    selection_root: str | None = None

    def __post_init__(self):
        if self.dataset not in DATASETS:
            raise ConfigError(f"Unknown dataset {self.dataset!r}. Valid datasets: {', '.join(DATASETS)}.")
        object.__setattr__(self, "input_size", validate_input_size(self.input_size))
        if self.crop_size is not None:
            crop = parse_input_size(self.crop_size)
            if min(crop) <= 0:
                raise ConfigError(f"crop_size must be positive. Received: crop_size={self.crop_size!r}")
            object.__setattr__(self, "crop_size", crop)
        if not isinstance(self.downsample, int) or self.downsample < 1:
            raise ConfigError(f"downsample must be an int >= 1. Received: downsample={self.downsample!r}")
        if not self.max_depth_m > 0:
            raise ConfigError(f"max_depth_m must be > 0. Received: max_depth_m={self.max_depth_m!r}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"{name} must be in [0, 1). Received: {name}={getattr(self, name)!r}")
        if not 0 <= self.hue <= 0.5:
            raise ConfigError(f"hue must be in [0, 0.5]. Received: hue={self.hue!r}")
        if self.validation not in ("full", "headers"):
            raise ConfigError(f"validation must be 'full' or 'headers'. Received: validation={self.validation!r}")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["input_size"] = list(self.input_size)
        out["crop_size"] = None if self.crop_size is None else list(self.crop_size)
        return out


MIXED_PRECISION = ("float32", "mixed_float16", "mixed_bfloat16")
STRATEGIES = ("auto", "default", "mirrored", "multi_worker")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How a model is trained, checkpointed and logged.

    Args:
        out_dir: Folder of run folders; the run writes `<out_dir>/<name>/`.
        name: Run name (default: dataset, variant and backbone).
        epochs: Training epochs (50 in the paper).
        steps_per_epoch: Steps per epoch; None = one pass over the split.
        batch_size: Global batch size, over all replicas (32 in the paper).
        learning_rate: Adam's initial learning rate (1e-4).
        min_learning_rate: The plateau schedule never goes below it (1e-5).
        plateau_patience: Epochs without a better validation loss before the
            learning rate is multiplied by `plateau_factor` (10 and 0.1).
        weight_decay: Adam's (decoupled) weight decay (0).
        loss: `"silog"` (KITTI) or `"l1"` (DIODE).
        variance_focus: SILog's lambda.
        val_split: Split evaluated after each epoch.
        eval_batch_size: Batch size of evaluation.
        max_val_samples: Evaluate on the first N validation samples only.
        checkpoint_every_steps: Also checkpoint every N steps (0: per epoch only).
        keep_checkpoints: How many checkpoints to keep.
        seed: Seed of weights, data order and augmentation.
        mixed_precision: `"float32"`, `"mixed_float16"` or `"mixed_bfloat16"`.
        strategy: `"auto"` (multi-worker under a TF_CONFIG cluster, mirrored
            with several GPUs, else default), or one of those by name.
        resume: Continue the run in the run folder from its last checkpoint.
        batchnorm_momentum: If set, the momentum of every BatchNormalization
            layer's moving statistics during training. keras.applications'
            MobileNetV2 uses 0.999, too slow for a short run from random
            init: its inference-mode statistics would still be the initial ones.
        sync_batchnorm: With several replicas, BatchNormalization normalises
            with the statistics of the global batch (all-reduced), so every
            replica keeps the same moving statistics and a per-replica batch
            of a few images still sees the paper's batch-32 statistics.
    """

    out_dir: str = "runs"
    name: str | None = None
    epochs: int = 50
    steps_per_epoch: int | None = None
    batch_size: int = 32
    learning_rate: float = 1e-4
    min_learning_rate: float = 1e-5
    plateau_patience: int = 10
    plateau_factor: float = 0.1
    weight_decay: float = 0.0
    loss: str = "silog"
    variance_focus: float = 0.85
    val_split: str = "val"
    eval_batch_size: int = 4
    max_val_samples: int | None = None
    checkpoint_every_steps: int = 0
    keep_checkpoints: int = 3
    seed: int = 0
    mixed_precision: str = "float32"
    strategy: str = "auto"
    resume: bool = False
    batchnorm_momentum: float | None = None
    sync_batchnorm: bool = True

    def __post_init__(self):
        if self.batchnorm_momentum is not None and not 0 <= self.batchnorm_momentum < 1:
            raise ConfigError(
                "batchnorm_momentum must be None or in [0, 1). "
                f"Received: batchnorm_momentum={self.batchnorm_momentum!r}")
        positive = ("epochs", "batch_size", "eval_batch_size", "plateau_patience", "keep_checkpoints")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be an int >= 1. Received: {name}={value!r}")
        for name in ("steps_per_epoch", "max_val_samples"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ConfigError(f"{name} must be None or an int >= 1. Received: {name}={value!r}")
        if not self.learning_rate > 0 or not 0 < self.min_learning_rate <= self.learning_rate:
            raise ConfigError(
                "learning rates must satisfy 0 < min_learning_rate <= learning_rate. Received: "
                f"learning_rate={self.learning_rate!r}, min_learning_rate={self.min_learning_rate!r}")
        if not 0 < self.plateau_factor < 1:
            raise ConfigError(f"plateau_factor must be in (0, 1). Received: plateau_factor={self.plateau_factor!r}")
        if self.loss not in ("silog", "l1"):
            raise ConfigError(f"Unknown loss {self.loss!r}. Valid losses: silog, l1.")
        if self.mixed_precision not in MIXED_PRECISION:
            raise ConfigError(
                f"Unknown mixed_precision {self.mixed_precision!r}. Valid values: {', '.join(MIXED_PRECISION)}.")
        if self.strategy not in STRATEGIES:
            raise ConfigError(f"Unknown strategy {self.strategy!r}. Valid strategies: {', '.join(STRATEGIES)}.")
        if self.checkpoint_every_steps < 0:
            raise ConfigError(f"checkpoint_every_steps must be >= 0. Received: {self.checkpoint_every_steps!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def read_run_config(path: str) -> dict:
    """A run folder's `config.json`: its `data`, `model` and `train` sections, each checked to be a mapping.

    Raises:
        ConfigError: naming the file, with the line and column of a syntax
            error, or the section that is missing or not a mapping.
    """
    saved = read_json(path)
    for section in ("data", "model", "train"):
        if not isinstance(saved, dict) or not isinstance(saved.get(section), dict):
            raise ConfigError(f"{path}: not a run's config: no {section!r} section (a mapping)")
    return saved


def run_setting(saved: dict, section: str, key: str, path: str):
    """`saved[section][key]` of a run's config, or a ConfigError naming the file and the missing setting."""
    if key not in saved[section]:
        raise ConfigError(f"{path}: not a run's config: no {section}.{key}")
    return saved[section][key]


_SCALAR_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,)}


def _check_type(owner: str, name: str, annotation: str, value) -> None:
    """Refuses a config value of the wrong type (a number that is text, a null where none is allowed, NaN)."""
    optional = annotation.endswith(" | None")
    base = annotation.removesuffix(" | None")
    if base not in _SCALAR_TYPES or (value is None and optional):
        return  # sizes are parsed by parse_input_size, which names what is wrong
    number = base in ("int", "float")
    valid = isinstance(value, _SCALAR_TYPES[base]) and not (number and isinstance(value, bool))
    if valid and base == "float":
        try:
            valid = math.isfinite(float(value))
        except OverflowError:
            valid = False
    if not valid:
        kind = {"int": "a whole number", "float": "a finite number", "str": "text", "bool": "true or false"}[base]
        raise ConfigError(f"{owner}.{name} must be {kind}{' or null' if optional else ''}. Received: {value!r}")


def from_dict(cls, values: dict[str, Any]):
    """Builds one of the config dataclasses from a dict, naming unknown fields."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"Unknown {cls.__name__} field(s) {unknown}. Valid fields: {sorted(known)}.")
    for field in dataclasses.fields(cls):
        if field.name in values:
            _check_type(cls.__name__, field.name, str(field.type), values[field.name])
    values = dict(values)
    for key in ("input_size", "crop_size"):
        if values.get(key) is not None and key in known:
            values[key] = parse_input_size(values[key])
    return cls(**values)
