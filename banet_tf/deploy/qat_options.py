"""The QAT fine-tune's settings, declared once for the two command lines that take them.

`python -m banet_tf.deploy.qat` takes them as `--steps`, `--batch-size`, ...;
`deploy/export_tflite.py --qat` as `--qat-steps`, `--qat-batch-size`, ... and
passes them on to that process. Outside the `qat` package, which switches
`tf.keras` to tf_keras on import, and free of TensorFlow, so that `--help`
is immediate.
"""

from __future__ import annotations

import argparse

# (flag, type, default, help, choices)
FINE_TUNE_OPTIONS = (
    ("steps", int, 100, "fine-tuning steps K", None),
    ("batch-size", int, 4, "fine-tuning batch size", None),
    ("learning-rate", float, 3e-6, "Adam's learning rate", None),
    ("target", str, "float", "what the fine-tune fits: the float model's own depth (distillation; a quantized "
     "model should reproduce its float model) or the ground truth with the run's loss", ("float", "ground-truth")),
    ("ranges", str, "calibrated", "the activation ranges during the fine-tune: kept as calibrated on the "
     "eval path's images, or moving averages of the augmented training batches", ("calibrated", "moving")),
)


def add_arguments(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """Adds `--<prefix><flag>` for each of `FINE_TUNE_OPTIONS`."""
    for flag, kind, default, text, choices in FINE_TUNE_OPTIONS:
        parser.add_argument(f"--{prefix}{flag}", type=kind, default=default, choices=choices,
                            help=f"{'with --qat: ' if prefix else ''}{text} (default {default})")


def check(parser: argparse.ArgumentParser, args: argparse.Namespace, prefix: str = "") -> None:
    """Counts >= 1 and a learning rate > 0, or `parser.error` naming the flag."""
    for flag, kind, _, _, _ in FINE_TUNE_OPTIONS:
        value = getattr(args, f"{prefix}{flag}".replace("-", "_"))
        if kind is int and value < 1:
            parser.error(f"--{prefix}{flag} must be >= 1, got {value}")
        if kind is float and not value > 0:
            parser.error(f"--{prefix}{flag} must be > 0, got {value}")


def forwarded(args: argparse.Namespace, prefix: str) -> list[str]:
    """The `--<flag> <value>` arguments of `python -m banet_tf.deploy.qat` from `--<prefix><flag>` ones."""
    command = []
    for flag, *_ in FINE_TUNE_OPTIONS:
        command += [f"--{flag}", str(getattr(args, f"{prefix}{flag}".replace("-", "_")))]
    return command
