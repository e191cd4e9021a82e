"""`banet-pipeline` (`deploy/pipeline.py`): the whole pipeline on the embedded default, each stage in its own process.

1. `banet-fit` (`training/fit.py`): train BANet-Full (mobilenet_v2) on the KITTI-layout sample;
2. `banet-export` (`deploy/export_tflite.py`): SavedModel, float32/float16/dynamic/int8/int8_gpu/integer-only
   `.tflite`, parity report;
3. `banet-infer` (`deploy/infer_tflite.py`): the int8 model under LiteRT, without TensorFlow, on the real
   Middlebury photo, with a latency benchmark.

Paths are relative to the current folder (the sample dataset goes to `data/sample_kitti/`, runs to `runs/`).

Exits non-zero when a stage fails or the parity thresholds are breached (after
running inference anyway, so that the depth images are there to look at).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import cv2

from banet_tf import fileio
from banet_tf.commands import COMMANDS, child_environment, module_command, prog
from banet_tf.data.middlebury import load_motorcycle
from banet_tf.errors import run
from banet_tf.runtime.imaging import write_image

# The flags passed on to training/fit.py and to deploy/export_tflite.py, as they are spelt there.
TRAINING_FLAGS = ("seed", "epochs", "steps_per_epoch", "max_val_samples")
EXPORT_FLAGS = ("formats", "parity_samples", "gpu_placement")


def _stage(title: str, command: str, args: list[str]) -> int:
    """Runs the installed command's module in its own process, in this folder, and returns its exit status."""
    print(f"\n=== {title}\n$ {command} {' '.join(args)}", flush=True)
    return subprocess.call(module_command(COMMANDS[command], *args), env=child_environment())


def _flags(args, *names: str) -> list[str]:
    """`--name value...` for each of `names` that was given."""
    flags = []
    for name in names:
        value = getattr(args, name)
        if value is not None:
            flags += [f"--{name.replace('_', '-')}", *map(str, value if isinstance(value, list) else [value])]
    return flags


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog=prog("python deploy/pipeline.py"), description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="export and run this finished run folder instead of training a new one")
    parser.add_argument("--runs", default="runs", help="folder of run folders (default runs)")
    parser.add_argument("--seed", type=int, help="training seed, passed to training/fit.py (default: its own, 0)")
    parser.add_argument("--epochs", type=int, help="training epochs, passed to training/fit.py (default: its own)")
    parser.add_argument("--steps-per-epoch", type=int,
                        help="training steps per epoch, passed to training/fit.py (default: the whole split)")
    parser.add_argument("--max-val-samples", type=int,
                        help="validate each epoch on the first N samples only, passed to training/fit.py")
    parser.add_argument("--parity-samples", type=int,
                        help="score the first N validation samples only in the parity report, passed to "
                             "deploy/export_tflite.py (default: all)")
    parser.add_argument("--gpu-placement", choices=("auto", "off"),
                        help="passed to deploy/export_tflite.py: off skips measuring where WebGPU runs each "
                             "file's ops (default auto)")
    parser.add_argument("--formats", nargs="+", metavar="FORMAT",
                        help="the .tflite formats to export, passed to deploy/export_tflite.py (default: all); "
                             "inference runs int8 where it is among them, else float32")
    parser.add_argument("--qat", action="store_true",
                        help="also quantization-aware fine-tuning and its int8 model in the export (about 5 more "
                             "minutes on 2 cores)")
    args = parser.parse_args(argv)
    if args.run is not None:
        for name in TRAINING_FLAGS:
            if getattr(args, name) is not None:
                parser.error(f"--{name.replace('_', '-')} trains a new run; it does not apply to --run")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.run is None:
        code = _stage("1/3 train", "banet-fit", ["--out", args.runs, *_flags(args, *TRAINING_FLAGS)])
        if code:
            return code
        run = fileio.latest_run(args.runs)
    else:
        run = args.run
    exporting = ["--run", run, *_flags(args, *EXPORT_FLAGS), *(["--qat"] if args.qat else [])]
    export_code = _stage("2/3 export and parity", "banet-export", exporting)
    if export_code not in (0, 1):
        return export_code

    photo = os.path.join(run, "export", "middlebury_motorcycle.png")
    write_image(photo, cv2.cvtColor(load_motorcycle()[0], cv2.COLOR_RGB2BGR))
    out = os.path.join(run, "depth")
    model = "int8" if args.formats is None or "int8" in args.formats else "float32"
    code = _stage("3/3 on-device inference (LiteRT, no TensorFlow)",
                  "banet-infer", [os.path.join(run, "export", f"banet_{model}.tflite"), photo, "--out", out,
                                  "--benchmark", "20"])
    if code:
        return code
    print(f"\nparity report: {os.path.join(run, 'export', 'parity.md')}")
    print(f"depth of the Middlebury photo: {os.path.join(out, 'middlebury_motorcycle_depth_color.png')} "
          f"(colour), _depth.png (uint16, metres x 256), _depth.npy (metres)")
    if export_code:
        print("the parity thresholds were breached: see the lines above the table", file=sys.stderr)
    return export_code


if __name__ == "__main__":
    sys.exit(run(main))
