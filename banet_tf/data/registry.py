"""One entry point from a `DataConfig` to the index of its split."""

from __future__ import annotations

from banet_tf.config import DataConfig
from banet_tf.data.csv_dataset import index_csv
from banet_tf.data.diode import index_diode
from banet_tf.data.index import DatasetIndex
from banet_tf.data.kitti import index_kitti


def index_dataset(config: DataConfig, split: str | None = None, progress: bool = True,
                  write_cache: bool = True) -> DatasetIndex:
    """Finds and validates the samples of `split` (default `config.split`).

    Unchanged files are taken from the index cache (`banet_tf.data.index_cache`);
    `write_cache=False` leaves the cache as it is (a multi-worker run's
    workers but its chief).
    """
    split = split or config.split
    common = {"validation": config.validation, "skip_bad": config.skip_bad, "progress": progress,
              "write_cache": write_cache}
    if config.dataset == "kitti":
        return index_kitti(config.data_root, split, config.raw_root, config.annotated_root, config.selection_root,
                           max_depth_m=config.max_depth_m, **common)
    if config.dataset == "diode":
        return index_diode(config.data_root, split, config.scene_type, **common)
    return index_csv(config.data_root, split, max_depth_m=config.max_depth_m, **common)
