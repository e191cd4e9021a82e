"""`deploy/infer_tflite.py`: depth from images, folders or videos with a `.tflite` model, on the device.

    python deploy/infer_tflite.py MODEL.tflite INPUT... --out DIR [--threads N] [--benchmark N] [--focal-px F]
        [--accelerator cpu|gpu|npu]

Runs under `ai_edge_litert` with numpy and OpenCV alone; TensorFlow is never
imported. Each image is fitted to the model's input (aspect kept, zero
padding), and the prediction is mapped back to the image's own size. For an
image `<stem>` it writes `<stem>_depth.png` (uint16, metres x 256: KITTI's
convention), `<stem>_depth.npy` (float32 metres) and `<stem>_depth_color.png`
(colour map with a legend in metres). A video `<stem>.mp4` gives
`<stem>_depth.mp4`, the colour-mapped depth frame by frame.

The model's metadata (`banet_tf.runtime.metadata`) says what it is and the
focal length of its training camera. Depth from one image is metric for
that camera; `--focal-px` (or `--intrinsics`) names the inputs' own, and the
depth is rescaled to it (`imaging.focal_scale`). Without either, the
training camera is assumed, and the run says so.

`--accelerator` runs the model with LiteRT's `CompiledModel` on a GPU or NPU,
the CPU taking the ops it cannot; where there is none, everything runs on
the CPU, and the start-up line says which and why.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import cv2
import numpy as np

from banet_tf import fileio
from banet_tf.commands import prog
from banet_tf.data.image_header import DEFAULT_MAX_PIXELS, MAX_PIXELS_VARIABLE, check_size
from banet_tf.errors import InputError, run
from banet_tf.runtime.imaging import (
    camera_matrix_fx,
    colorize_depth,
    colour_scale,
    fit_to_input,
    focal_scale,
    read_rgb,
    restore_to_image,
    write_depth_outputs,
)
from banet_tf.runtime.litert import ACCELERATORS, KERNELS, DepthModel
from banet_tf.runtime.metadata import summary

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm")


def collect_inputs(paths: list[str]) -> list[tuple[str, str]]:
    """`[(kind, path)]` with kind `"image"` or `"video"`; a folder gives its images, sorted."""
    found = []
    for path in paths:
        if os.path.isdir(path):
            images = sorted(os.path.join(path, name) for name in os.listdir(path)
                            if name.lower().endswith(IMAGE_EXTENSIONS) and not name.startswith("."))
            if not images:
                raise InputError(f"{path}: the folder holds no images ({', '.join(IMAGE_EXTENSIONS)})")
            found.extend(("image", image) for image in images)
        elif not os.path.exists(path):
            raise InputError(f"input not found: {path}")
        elif path.lower().endswith(IMAGE_EXTENSIONS):
            found.append(("image", path))
        elif path.lower().endswith(VIDEO_EXTENSIONS):
            found.append(("video", path))
        else:
            raise InputError(f"{path}: not an image ({', '.join(IMAGE_EXTENSIONS)}) "
                             f"or a video ({', '.join(VIDEO_EXTENSIONS)})")
    return found


def _unique_stems(inputs: list[tuple[str, str]]) -> list[str]:
    stems, seen = [], {}
    for _, path in inputs:
        stem = os.path.splitext(os.path.basename(path))[0]
        seen[stem] = seen.get(stem, 0) + 1
        stems.append(stem if seen[stem] == 1 else f"{stem}_{seen[stem]}")
    return stems


def predict_image(model, image, focal_px: float | None = None):
    """Depth in metres at the image's own size.

    `focal_px`: the image's focal length in pixels. The depth is rescaled
    from the training camera's to it (`imaging.focal_scale`); None keeps the
    network's own output, which is metric for the training camera.
    """
    network_input, placement = fit_to_input(image, model.input_size)
    depth = restore_to_image(model.predict(network_input), placement)
    if focal_px is None:
        return depth
    return depth * np.float32(focal_scale(focal_px, placement, model.require_training_focal_px()))


def run_video(model, path: str, out_path: str, max_depth_m: float | None, log=print,
              focal_px: float | None = None) -> int:
    """Writes the colour-mapped depth of every frame of `path` to `out_path`; returns the frame count."""
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        raise InputError(f"{path}: could not open the video (unreadable or an unsupported codec)")
    check_size(int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), path)
    fps = capture.get(cv2.CAP_PROP_FPS) or 10.0
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    frames, writer = 0, None
    try:
        with fileio.atomic_path(out_path) as tmp:
            while True:
                ok, frame = capture.read()
                if not ok:
                    break
                depth = predict_image(model, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), focal_px)
                if max_depth_m is None:
                    max_depth_m = colour_scale(depth)  # the first frame's, fixed for the video: no flicker
                colored = colorize_depth(depth, max_depth_m)
                if writer is None:
                    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                             (colored.shape[1], colored.shape[0]))
                    if not writer.isOpened():
                        raise OSError(f"could not open a video writer for {out_path}")
                writer.write(colored)
                frames += 1
                if frames % 25 == 0:
                    log(f"  {path}: frame {frames}" + (f"/{total}" if total else ""))
            if writer is not None:
                writer.release()
                writer = None
            if frames == 0:
                raise InputError(f"{path}: the video has no readable frame")
    finally:
        if writer is not None:
            writer.release()
        capture.release()
    return frames


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        prog=prog("python deploy/infer_tflite.py"),
        description="Predict depth with a BANet .tflite model under LiteRT (no TensorFlow needed): images, "
        "folders of images, and videos.")
    parser.add_argument("model", help="the .tflite model (float32, float16, dynamic-range, int8 or integer-only)")
    parser.add_argument("inputs", nargs="*", help="image files, folders of images, or video files")
    parser.add_argument("--out", default=os.path.join("runs", "infer"), help="output folder (default runs/infer)")
    parser.add_argument("--threads", type=int, default=2, help="interpreter CPU threads (default 2)")
    parser.add_argument("--accelerator", choices=ACCELERATORS, default=None,
                        help="run the model with LiteRT's CompiledModel on this accelerator, the CPU taking the ops "
                             "it cannot; without a GPU or NPU everything runs on the CPU and the run says why "
                             "(default: the LiteRT interpreter on the CPU; on the CPU both give the same depth in "
                             "the same time)")
    parser.add_argument("--kernels", choices=KERNELS, default="xnnpack",
                        help="the interpreter's CPU kernels: xnnpack (default, LiteRT's CPU delegate) or builtin "
                             "(LiteRT's own kernels without it, as a runtime built without XNNPACK or an NPU's CPU "
                             "fallback runs them; their int8 arithmetic rounds differently)")
    parser.add_argument("--benchmark", type=int, default=0, metavar="N",
                        help="also time N invocations and print the median and p90 latency")
    parser.add_argument("--max-depth", type=float, default=None,
                        help="top of the colour scale in metres (default: each image's 99th percentile)")
    parser.add_argument("--max-pixels", type=int, default=None, metavar="N",
                        help="refuse an image or video frame of more than N pixels, read from its header before "
                             f"anything is decoded (default {DEFAULT_MAX_PIXELS}, or {MAX_PIXELS_VARIABLE})")
    camera = parser.add_mutually_exclusive_group()
    camera.add_argument("--focal-px", type=float, default=None, metavar="F",
                        help="focal length fx of the inputs' camera, in pixels of the images as given: the depth is "
                             "rescaled from the training camera's (recorded in the model) to it, the fitting to the "
                             "model's input included (default: the training camera is assumed)")
    camera.add_argument("--intrinsics", metavar="FILE",
                        help="like --focal-px, fx read from a 3x3 camera matrix written row by row (KITTI's "
                             "intrinsics/*.txt)")
    args = parser.parse_args(argv)
    if not args.inputs and not args.benchmark:
        parser.error("give at least one input (or --benchmark N to time the model alone)")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.benchmark < 0:
        parser.error(f"--benchmark must be >= 0, got {args.benchmark}")
    if args.max_pixels is not None and args.max_pixels < 1:
        parser.error(f"--max-pixels must be >= 1, got {args.max_pixels}")
    if args.focal_px is not None and not (np.isfinite(args.focal_px) and args.focal_px > 0):
        parser.error(f"--focal-px must be a focal length in pixels > 0, got {args.focal_px}")
    return args


def camera_message(model, focal_px: float | None) -> str:
    """What the run says of the camera: the rescaling, or that the training camera is assumed."""
    trained = model.training_focal_px
    if focal_px is None:
        at = f" (focal {trained:.1f} px at the model's input)" if trained else ""
        return (f"camera: the training camera is assumed{at}; for another camera give --focal-px, or the depth "
                "is scaled by the ratio of the two focal lengths")
    return f"camera: fx {focal_px:.1f} px; depth rescaled from the training camera's {trained:.1f} px at the input"


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.max_pixels is not None:
        os.environ[MAX_PIXELS_VARIABLE] = str(args.max_pixels)
    inputs = collect_inputs(args.inputs)
    if args.kernels != "xnnpack" and args.accelerator is not None:
        raise InputError(f"--kernels {args.kernels} is for the interpreter; leave out --accelerator")
    model = DepthModel(args.model, threads=args.threads, accelerator=args.accelerator, kernels=args.kernels)
    with model:  # a CompiledModel is released before the process ends, quietly
        return _predict_all(args, model, inputs)


def _predict_all(args, model, inputs) -> int:
    focal_px = args.focal_px
    if args.intrinsics:
        if not os.path.isfile(args.intrinsics):
            raise InputError(f"--intrinsics: file not found: {args.intrinsics}")
        try:
            focal_px = camera_matrix_fx(args.intrinsics)
        except ValueError as error:
            raise InputError(f"--intrinsics: {error}") from error
    if focal_px is not None:
        model.require_training_focal_px()  # before any output is written
    h, w = model.input_size
    if model.description is None:
        print(f"warning: {args.model}: {summary(None)}", file=sys.stderr)
    else:
        print(f"model: {summary(model.description)}")
    print(f"{args.model}: {h}x{w} {model.input_dtype.name} input, {args.threads} thread(s), "
          f"{len(inputs)} input(s); runs on {model.engine}")
    print(camera_message(model, focal_px))
    try:
        for (kind, path), stem in zip(inputs, _unique_stems(inputs), strict=True):
            start = time.perf_counter()
            if kind == "image":
                depth = predict_image(model, read_rgb(path), focal_px)
                paths = write_depth_outputs(args.out, stem, depth, args.max_depth)
                print(f"{path}: {1000 * (time.perf_counter() - start):.0f} ms, depth {depth.min():.2f}-"
                      f"{depth.max():.2f} m -> {paths['color']}")
            else:
                out_path = os.path.join(args.out, f"{stem}_depth.mp4")
                frames = run_video(model, path, out_path, args.max_depth, focal_px=focal_px)
                seconds = time.perf_counter() - start
                print(f"{path}: {frames} frames, {frames / seconds:.1f} frames/s -> {out_path}")
    except (ValueError, OSError) as error:
        # Besides the project's own errors (an undecodable image): a folder that cannot be written,
        # a depth beyond the uint16 PNG's 256 m.
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.benchmark:
        result = model.benchmark(args.benchmark)
        print(f"latency over {result['runs']} runs, {result['threads']} thread(s): median "
              f"{result['median_ms']:.1f} ms, p90 {result['p90_ms']:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
