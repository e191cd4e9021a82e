"""Parameters and multiply-accumulates of a BANet model, split by part.

    python -m banet_tf.summary --variant full --backbone densenet161 --input-size 384x512 [--json]

Parameters follow PyTorch's convention, as the paper's tables do: BN moving
statistics are not trainable parameters (they do count in "total"). MACs are
those of convolutions and fully connected layers for one image; BN folds into
the preceding convolution at export and costs none.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import keras

from banet_tf.config import BACKBONES, VARIANTS, ModelConfig, parse_input_size
from banet_tf.errors import run
from banet_tf.layers import DirectionalAttention
from banet_tf.models import names
from banet_tf.models.backbones import BACKBONE_NAME
from banet_tf.models.estimator import build_banet_from_config

PARTS = ("backbone", "d2s_modules", "attention", "fusion")


def part_of(layer_name: str) -> str:
    """Which part of BANet a top-level layer belongs to.

    `d2s_modules` holds the D2S modules (and BANet-Vanilla's single 1x1 conv
    + D2S), `attention` the 9x9 attention convolutions a^f_i, a^b_i and their
    concatenations, `fusion` the 3x3 conv G, the softmax, Eq. 3 and the output.
    """
    if layer_name in (BACKBONE_NAME, names.INPUT, names.PREPROCESSING):
        return "backbone"
    if layer_name.startswith(("d2s_", "vanilla_")) or layer_name == "features":  # d2s_*_maps: a concatenation
        return "d2s_modules"
    if layer_name in ("forward_attention", "backward_attention"):
        return "attention"
    return "fusion"


def layer_macs(layer: keras.layers.Layer) -> int:
    """Multiply-accumulates of one call of `layer` on one image."""
    if isinstance(layer, keras.Model):
        return sum(layer_macs(inner) for inner in layer.layers)
    if isinstance(layer, DirectionalAttention):
        _, h, w, _ = layer.output.shape
        return h * w * layer.macs_per_pixel()
    if isinstance(layer, keras.layers.DepthwiseConv2D):
        _, h, w, c = layer.output.shape
        kh, kw = layer.kernel_size
        return h * w * kh * kw * c
    if isinstance(layer, keras.layers.Conv2D):
        _, h, w, c_out = layer.output.shape
        c_in = layer.input.shape[-1]
        kh, kw = layer.kernel_size
        return h * w * kh * kw * (c_in // layer.groups) * c_out
    if isinstance(layer, keras.layers.Dense):
        shape = layer.input.shape
        return math.prod(shape[1:-1]) * shape[-1] * layer.units
    return 0


def _count(weights) -> int:
    return sum(math.prod(w.shape) for w in weights)


def summarize(model: keras.Model) -> dict:
    """Trainable/total parameters and MACs of a `build_banet` model, by part.

    Returns:
        `{"parameters": {"trainable", "total", "by_part": {part: {"trainable", "total"}}},
        "macs": {"total", "by_part": {part: n}}}`, where part is one of `PARTS`.
    """
    by_part = {part: {"trainable": 0, "total": 0, "macs": 0} for part in PARTS}
    for layer in model.layers:
        counts = by_part[part_of(layer.name)]
        counts["trainable"] += _count(layer.trainable_weights)
        counts["total"] += _count(layer.weights)
        counts["macs"] += layer_macs(layer)
    return {
        "parameters": {
            "trainable": sum(p["trainable"] for p in by_part.values()),
            "total": sum(p["total"] for p in by_part.values()),
            "by_part": {k: {"trainable": v["trainable"], "total": v["total"]} for k, v in by_part.items()},
        },
        "macs": {
            "total": sum(p["macs"] for p in by_part.values()),
            "by_part": {k: v["macs"] for k, v in by_part.items()},
        },
    }


def format_summary(config: ModelConfig, summary: dict) -> str:
    """A plain-text table of `summarize`'s result."""
    h, w = config.input_size
    params, macs = summary["parameters"], summary["macs"]
    lines = [
        f"BANet-{config.variant} on {config.backbone} at {h}x{w}",
        f"{'part':<12} {'trainable (M)':>14} {'total (M)':>10} {'MACs (G)':>9}",
    ]
    for part in PARTS:
        p = params["by_part"][part]
        lines.append(
            f"{part:<12} {p['trainable'] / 1e6:>14.3f} {p['total'] / 1e6:>10.3f} {macs['by_part'][part] / 1e9:>9.3f}"
        )
    lines.append(
        f"{'all':<12} {params['trainable'] / 1e6:>14.3f} {params['total'] / 1e6:>10.3f} {macs['total'] / 1e9:>9.3f}"
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m banet_tf.summary",
        description="Print the parameters and multiply-accumulates of a BANet model, split into "
        "backbone, D2S modules, attention and fusion. Builds the model with random weights; "
        "nothing is downloaded.",
    )
    parser.add_argument("--variant", default="full", choices=VARIANTS, help="BANet variant (default: full)")
    parser.add_argument(
        "--backbone", default="densenet161", choices=BACKBONES, help="backbone network (default: densenet161)"
    )
    parser.add_argument(
        "--input-size",
        default="192x608",
        help="network input HxW, multiples of 32; the paper uses 192x608 (KITTI) and 384x512 (DIODE) "
        "(default: 192x608)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args(argv)
    try:
        config = ModelConfig(
            variant=args.variant, backbone=args.backbone, input_size=parse_input_size(args.input_size)
        )
    except ValueError as error:
        parser.error(str(error))


    summary = summarize(build_banet_from_config(config))
    if args.json:
        print(json.dumps({"config": config.to_dict(), **summary}, indent=2))
    else:
        print(format_summary(config, summary))
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
