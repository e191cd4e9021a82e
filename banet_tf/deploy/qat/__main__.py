"""`python -m banet_tf.deploy.qat`: tf_keras for the whole process, then QAT's command line."""

import os
import sys

# tfmot imports tf_keras through tf.keras; make that explicit before TensorFlow loads.
os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")

from banet_tf.deploy.qat.cli import main  # noqa: E402
from banet_tf.errors import run  # noqa: E402

sys.exit(run(main))
