"""`training/fit.py`: resolve the configuration, make sure the data exists, train.

TensorFlow loads inside `main` (the trainer) and the sample's renderer inside `ensure_sample`, once the
arguments are checked, so that `--help` and argument errors are immediate.
"""

from __future__ import annotations

import os
import sys

from banet_tf.errors import run
from banet_tf.training.options import SAMPLE_COUNT, resolve

# Exit codes besides 0, 1 (a bug) and 2 (bad input, `banet_tf.errors.run`).
EXIT_INTERRUPTED = 130
EXIT_DIVERGED = 3


def ensure_sample(root: str, log=print) -> None:
    """Writes the embedded KITTI-layout sample on first use; reuses it afterwards."""
    marker = os.path.join(root, ".complete")
    if os.path.isfile(marker):
        return
    from banet_tf import fileio
    from banet_tf.data.sample import write_kitti_sample

    log(f"writing the KITTI-layout sample dataset ({SAMPLE_COUNT} samples) to {root} ...")
    counts = write_kitti_sample(root, SAMPLE_COUNT, seed=0)
    # Written last: a dataset interrupted half-way is rewritten on the next run.
    fileio.write_json(marker, counts)


def main(argv=None) -> int:
    data, model, train, sample = resolve(argv)
    if sample:
        ensure_sample(data.data_root)
    from banet_tf.training.trainer import TrainingDiverged, TrainingInterrupted
    from banet_tf.training.trainer import train as run_training

    try:
        run_training(data, model, train)
    except (TrainingInterrupted, TrainingDiverged) as error:
        # Expected ends of a run: the message says what was kept and how to go on.
        print(f"\n{error}", file=sys.stderr)
        return EXIT_INTERRUPTED if isinstance(error, TrainingInterrupted) else EXIT_DIVERGED
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
