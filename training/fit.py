"""Train BANet: `python training/fit.py --help` lists every flag.

With no arguments: a short CPU run on the embedded KITTI-layout sample.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf.errors import run  # noqa: E402
from banet_tf.training.fit import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(run(main))
