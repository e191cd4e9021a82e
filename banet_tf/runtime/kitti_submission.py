"""`deploy/kitti_submission.py`: the KITTI depth-prediction benchmark's test set, ready to upload.

    python deploy/kitti_submission.py MODEL.tflite --data-root /data/kitti [--out submission.zip]

Predicts every image of `depth_selection/test_depth_prediction_anonymous/image/`
(500 on the real benchmark) with a `.tflite` model under LiteRT, and writes a
zip whose root holds one depth PNG per image, with the image's own name and
size in the benchmark's encoding (uint16, metres x 256). TensorFlow is not
imported. The zip is written atomically: it is complete or absent.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import zipfile

import cv2

from banet_tf import fileio
from banet_tf.commands import prog
from banet_tf.data.kitti import index_kitti
from banet_tf.errors import run
from banet_tf.runtime.imaging import depth_to_png16, read_rgb
from banet_tf.runtime.infer import predict_image
from banet_tf.runtime.litert import DepthModel

BENCHMARK_IMAGES = 500


def write_submission(model, samples, out_path: str, log=print) -> int:
    """Predicts `samples` (KITTI test `Sample`s) and writes the zip; returns the number of PNGs."""
    start = time.perf_counter()
    with fileio.atomic_path(out_path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
        for i, sample in enumerate(samples, start=1):
            depth = predict_image(model, read_rgb(sample.image))
            ok, png = cv2.imencode(".png", depth_to_png16(depth))
            if not ok:
                raise OSError(f"could not encode the depth of {sample.image} as PNG")
            archive.writestr(os.path.basename(sample.image), png.tobytes())
            if i % 50 == 0 or i == len(samples):
                rate = i / (time.perf_counter() - start)
                log(f"  {i}/{len(samples)} images, {rate:.1f} images/s")
    return len(samples)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=prog("python deploy/kitti_submission.py"),
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="the .tflite model")
    parser.add_argument("--data-root", required=True,
                        help="KITTI folder holding depth_selection/ (or the depth_selection folder's parent)")
    parser.add_argument("--selection-root", help="depth_selection/, if not under --data-root")
    parser.add_argument("--out", default="kitti_submission.zip", help="the zip to write (default kitti_submission.zip)")
    parser.add_argument("--threads", type=int, default=2, help="interpreter CPU threads (default 2)")
    args = parser.parse_args(argv)


    model = DepthModel(args.model, threads=args.threads)
    index = index_kitti(args.data_root, "test", selection_root=args.selection_root)
    if len(index) != BENCHMARK_IMAGES:
        print(f"note: {len(index)} test images, the benchmark has {BENCHMARK_IMAGES}", file=sys.stderr)
    print(f"{index.describe()}; predicting with {args.model}")
    try:
        count = write_submission(model, index.samples, args.out)
    except (ValueError, OSError) as error:
        # Writing the zip: a folder that cannot be written, a depth beyond the uint16 PNG's 256 m.
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {count} depth PNGs (uint16, metres x 256), named as the test images")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
