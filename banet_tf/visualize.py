"""The stage-wise attention of a BANet model on one image (the paper's Fig. 4).

    python -m banet_tf.visualize runs/kitti_full_densenet161/best.keras photo.png --out runs/attention
    python -m banet_tf.visualize best.keras middlebury --out runs/attention

Writes into `--out`:
- `input.png`: the image as the network sees it (resized, padding cut off);
- `depth.png`: the predicted depth, colour-mapped, with a legend in metres;
- `attention_A1.png` .. `attention_A5.png`: the per-pixel stage weights A_i
  of Eq. 2 (softmax over the stages), on one 0..1 scale;
- `forward_attention_a1.png` .. `_a5.png` and `backward_attention_a1.png` ..
  `_a5.png`: the maps a^f_i and a^b_i of Eq. 1 (the 9x9 convolutions before
  the fusion), each direction on one scale;
- `figure.png`: all of the above in one figure, a row per kind;
- `maps.npz`: the model's own tensors behind the pictures, float32 at the
  network's resolution (padding included): `depth`, `attention`,
  `forward_attention`, `backward_attention`, and `valid_size`.

A variant without a direction (forward, backward) writes only the maps it
has; BANet-Vanilla has no attention and writes the input and depth only.

TensorFlow and the model load inside the functions that need them, once the arguments are checked, so that
`--help` and argument errors are immediate.
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np

from banet_tf import fileio
from banet_tf.errors import run
from banet_tf.runtime import imaging

MIDDLEBURY = "middlebury"
# Each kind of map, by the name `expose_intermediates` gives it (also its files' stem): (symbol, panel title).
MAP_KINDS = (
    ("attention", "A", "A_{i}: weight of stage {i} (Eq. 2)"),
    ("forward_attention", "a", "a^f_{i}: forward attention, stage {i}"),
    ("backward_attention", "a", "a^b_{i}: backward attention, stage {i}"),
)
PANEL_WIDTH = 360


def attention_maps(model, rgb: np.ndarray) -> dict[str, np.ndarray]:
    """Runs `model` on one image and returns its depth and attention tensors.

    Args:
        model: A `BanetDepthEstimator` (from `build_banet` or `load_model`).
        rgb: (h, w, 3) RGB image in [0, 255].

    Returns:
        `input` (H, W, 3) float32 network input, `valid_size` (the unpadded
        (h, w) inside it), `depth` (H, W) metres, and those of `attention`,
        `forward_attention`, `backward_attention` the variant has, (H, W, 5).
    """
    from banet_tf.models.estimator import expose_intermediates

    network_input, placement = imaging.fit_to_input(rgb, model.input_size)
    outputs = expose_intermediates(model)(network_input[None], training=False)
    maps = {"input": network_input, "valid_size": np.array(placement.valid_size),
            "depth": np.asarray(outputs["depth"])[0, ..., 0]}
    for name, *_ in MAP_KINDS:
        if name in outputs:
            maps[name] = np.asarray(outputs[name])[0]
    return maps


def _titled(image: np.ndarray, title: str) -> np.ndarray:
    """`image` scaled to the panel width under a white title bar."""
    scale = PANEL_WIDTH / image.shape[1]
    image = cv2.resize(image, (PANEL_WIDTH, max(1, round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    bar = np.full((24, PANEL_WIDTH, 3), 255, np.uint8)
    cv2.putText(bar, title, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def _grid(rows: list[list[np.ndarray]]) -> np.ndarray:
    width = max(len(r) for r in rows) * PANEL_WIDTH
    stacked = []
    for row in rows:
        height = max(p.shape[0] for p in row)
        line = np.full((height, width, 3), 255, np.uint8)
        for k, panel in enumerate(row):
            line[: panel.shape[0], k * PANEL_WIDTH : (k + 1) * PANEL_WIDTH] = panel
        stacked.append(line)
    return np.concatenate(stacked, axis=0)


def write_figures(maps: dict[str, np.ndarray], out_dir: str, max_depth_m: float | None = None) -> dict[str, str]:
    """Writes the PNGs, the combined figure and `maps.npz` of `attention_maps`' result.

    Returns:
        Every written path, by a short name (`input`, `depth`, `attention_A1`, ..., `figure`, `maps`).
    """
    h, w = (int(v) for v in maps["valid_size"])
    paths = {}

    def write(key, image):
        paths[key] = os.path.join(out_dir, f"{key}.png")
        imaging.write_image(paths[key], image)
        return image

    input_image = write("input", np.uint8(np.clip(maps["input"][:h, :w], 0, 255))[..., ::-1])
    depth_image = write("depth", imaging.colorize_depth(maps["depth"][:h, :w], max_depth_m))
    rows = [[_titled(input_image, "input"), _titled(depth_image, "predicted depth")]]
    for name, symbol, title in MAP_KINDS:
        if name not in maps:
            continue
        stack = maps[name][:h, :w]
        # A sums to 1 over the stages, so one 0..1 scale; a^f and a^b are logits, on their own range.
        low, high = (0.0, 1.0) if name == "attention" else (float(stack.min()), float(stack.max()))
        if high <= low:
            high = low + 1.0
        row = []
        for i in range(stack.shape[-1]):
            key = f"{name}_{symbol}{i + 1}"
            image = write(key, imaging.colorize_map(stack[..., i], low, high))
            row.append(_titled(image, title.format(i=i + 1)))
        rows.append(row)
    paths["figure"] = os.path.join(out_dir, "figure.png")
    imaging.write_image(paths["figure"], _grid(rows))
    paths["maps"] = os.path.join(out_dir, "maps.npz")
    arrays = {k: np.asarray(v, np.float32) for k, v in maps.items() if k not in ("input", "valid_size")}
    with fileio.atomic_path(paths["maps"]) as tmp:
        np.savez(tmp, valid_size=np.asarray(maps["valid_size"]), **arrays)
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m banet_tf.visualize",
        description="Write the predicted depth and the stage-wise attention maps of a BANet model on one "
        "image: the input, the depth with a legend in metres, the five stage weights A_1..A_5, and the "
        "forward and backward attention maps, as separate PNGs and as one figure, plus maps.npz.",
    )
    parser.add_argument("model", help="a BANet .keras model (training/fit.py writes runs/<name>/best.keras)")
    parser.add_argument("image", help=f"an RGB image file, or '{MIDDLEBURY}' for the Middlebury 2014 scene "
                        "that scikit-image ships")
    parser.add_argument("--out", required=True, help="output folder (created if needed)")
    parser.add_argument("--max-depth", type=float, default=None,
                        help="top of the depth colour scale in metres (default: the 99th percentile)")
    args = parser.parse_args(argv)
    if args.max_depth is not None and not args.max_depth > 0:
        parser.error(f"--max-depth must be > 0 metres. Received: {args.max_depth}")
    if not os.path.isfile(args.model):
        parser.error(f"model file not found: {args.model}")
    try:
        if args.image == MIDDLEBURY:
            from banet_tf.data.middlebury import load_motorcycle

            rgb, _ = load_motorcycle()
        else:
            rgb = imaging.read_rgb(args.image)
    except (FileNotFoundError, ValueError) as error:
        parser.error(str(error))

    from banet_tf.models.estimator import load_model

    try:
        model = load_model(args.model)
    except (ValueError, OSError) as error:
        parser.error(f"could not load {args.model} as a Keras model: {error}")
    maps = attention_maps(model, rgb)
    paths = write_figures(maps, args.out, args.max_depth)
    missing = [name for name, *_ in MAP_KINDS if name not in maps]
    print(f"wrote {len(paths)} files to {args.out}: figure.png, depth.png, "
          f"{sum(k.startswith(('attention_', 'forward_', 'backward_')) for k in paths)} attention maps, maps.npz")
    if missing:
        print(f"{model.name} has no {', '.join(missing)} (variant without them)")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
