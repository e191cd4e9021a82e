"""The browser depth page for an export folder, on 127.0.0.1: `python deploy/serve_web.py --help`."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf.errors import run  # noqa: E402
from banet_tf.runtime.web_server import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(run(main))
