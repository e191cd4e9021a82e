"""`training/fit.py`: resolve the configuration, make sure the data exists, train."""

from __future__ import annotations

import os

from banet_tf.training.options import SAMPLE_COUNT, resolve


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
    from banet_tf.training.trainer import main_guard
    from banet_tf.training.trainer import train as run_training

    return main_guard(run_training, data, model, train)
