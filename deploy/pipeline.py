"""Train, export and run on the device, on the embedded default: `python deploy/pipeline.py --help`."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf.deploy.pipeline import main  # noqa: E402
from banet_tf.errors import run  # noqa: E402

if __name__ == "__main__":
    sys.exit(run(main))
