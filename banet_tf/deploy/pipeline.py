"""`deploy/pipeline.py`: the whole pipeline on the embedded default, each stage in its own process.

1. `training/fit.py`: train BANet-Full (mobilenet_v2) on the KITTI-layout sample;
2. `deploy/export_tflite.py`: SavedModel, float32/float16/dynamic/int8/int8_gpu/integer-only `.tflite`,
   parity report;
3. `deploy/infer_tflite.py`: the int8 model under LiteRT, without TensorFlow, on the real
   Middlebury photo, with a latency benchmark.

Exits non-zero when a stage fails or the parity thresholds are breached (after
running inference anyway, so that the depth images are there to look at).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

from banet_tf.errors import run

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _stage(title: str, args: list[str]) -> int:
    print(f"\n=== {title}\n$ python {' '.join(os.path.relpath(a, ROOT) if os.path.isabs(a) else a for a in args)}",
          flush=True)
    return subprocess.call([sys.executable, *args], cwd=ROOT)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python deploy/pipeline.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="export and run this finished run folder instead of training a new one")
    parser.add_argument("--runs", default="runs", help="folder of run folders (default runs)")
    parser.add_argument("--seed", type=int, help="training seed, passed to training/fit.py (default: its own, 0)")
    parser.add_argument("--qat", action="store_true",
                        help="also quantization-aware fine-tuning and its int8 model in the export (about 5 more "
                             "minutes on 2 cores)")
    args = parser.parse_args(argv)

    if args.run is None:
        seed = [] if args.seed is None else ["--seed", str(args.seed)]
        code = _stage("1/3 train", [os.path.join(ROOT, "training", "fit.py"), "--out", args.runs, *seed])
        if code:
            return code
        from banet_tf.deploy.export import latest_run

        run = latest_run(args.runs)
    else:
        if args.seed is not None:
            parser.error("--seed trains a new run; it does not apply to --run")
        run = args.run
    export_code = _stage("2/3 export and parity", [os.path.join(ROOT, "deploy", "export_tflite.py"), "--run", run,
                                                   *(["--qat"] if args.qat else [])])
    if export_code not in (0, 1):
        return export_code

    import cv2

    from banet_tf.data.middlebury import load_motorcycle
    from banet_tf.runtime.imaging import write_image

    photo = os.path.join(run, "export", "middlebury_motorcycle.png")
    write_image(photo, cv2.cvtColor(load_motorcycle()[0], cv2.COLOR_RGB2BGR))
    out = os.path.join(run, "depth")
    code = _stage("3/3 on-device inference (LiteRT, no TensorFlow)",
                  [os.path.join(ROOT, "deploy", "infer_tflite.py"), os.path.join(run, "export", "banet_int8.tflite"),
                   photo, "--out", out, "--benchmark", "20"])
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
