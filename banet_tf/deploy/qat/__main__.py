import sys

from banet_tf.deploy.qat.cli import main
from banet_tf.errors import run

sys.exit(run(main))
