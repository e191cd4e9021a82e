"""The BANet paper's result tables, row by row (Tables I-IV).

Each table is one dataset split at the paper's input size; each row is one
variant with its trainable parameters (millions), its GPU time (ms, RTX 2080
Ti) and the nine metrics of `banet_tf.metrics.METRIC_NAMES`. `configs/` holds
the training recipe of every row, and `training/evaluate.py` prints a trained
model's row beside the paper's.
"""

from __future__ import annotations

import dataclasses

from banet_tf.metrics import METRIC_NAMES

_COLUMNS = ("params_m", "ms", *METRIC_NAMES)


@dataclasses.dataclass(frozen=True)
class PaperTable:
    """One of the paper's tables.

    Args:
        key: `kitti`, `diode_indoors`, `diode_outdoor` or `diode_all`; also the
            prefix of its config files (`configs/<key>_<variant>.yaml`).
        title: The table as the paper captions it.
        dataset: `kitti` or `diode`.
        scene_type: DIODE's scene type (`all` for KITTI).
        split: The evaluated split, as `training/evaluate.py --split` names it.
        input_size: The network input `(height, width)`.
        max_depth_m: The depth range.
        rows: Variant -> column -> value.
    """

    key: str
    title: str
    dataset: str
    scene_type: str
    split: str
    input_size: tuple[int, int]
    max_depth_m: float
    rows: dict[str, dict[str, float]]


def _rows(text: str) -> dict[str, dict[str, float]]:
    rows = {}
    for line in text.strip().splitlines():
        variant, *values = line.split()
        assert len(values) == len(_COLUMNS), line
        rows[variant] = dict(zip(_COLUMNS, map(float, values), strict=True))
    return rows


#          params ms  silog  sqrel  absrel mae  rmse  irmse   d25   d56   d95
TABLES = {
    table.key: table
    for table in (
        PaperTable("diode_indoors", "Table I: DIODE Indoor val", "diode", "indoors", "val", (384, 512), 50.0, _rows("""
vanilla  28.73 21 18.78 27.75 34.36 1.43 1.61 175.35 51.28 70.63 81.32
forward  32.58 28 18.39 25.81 35.49 1.49 1.65 179.58 47.53 68.63 80.91
backward 32.58 28 18.25 24.43 34.19 1.46 1.62 176.02 48.94 69.50 81.52
markov   35.64 31 18.62 21.78 32.58 1.44 1.61 173.58 48.99 72.28 82.29
local    35.08 32 18.83 23.65 33.49 1.43 1.59 172.11 49.71 71.18 82.88
full     35.64 33 18.43 26.49 34.99 1.45 1.61 177.22 48.48 70.66 82.26
""")),
        PaperTable("diode_outdoor", "Table II: DIODE Outdoor val", "diode", "outdoor", "val", (384, 512), 300.0,
                   _rows("""
vanilla  28.73 21 37.38 217.52 39.53 4.19 6.93 92.85 58.95 81.42 90.09
forward  32.58 28 37.59 202.70 38.80 4.25 7.00 93.40 58.46 80.81 89.72
backward 32.58 28 36.89 215.27 39.15 4.21 6.86 92.44 57.89 81.34 90.37
markov   35.64 31 37.61 226.07 39.86 4.27 6.97 92.86 58.46 81.24 90.00
local    35.08 32 36.54 218.54 39.23 4.11 6.78 92.72 59.68 82.35 90.56
full     35.64 33 37.17 210.97 38.50 4.20 6.94 92.26 58.66 81.53 90.33
""")),
        PaperTable("diode_all", "Table III: DIODE All (Indoor+Outdoor) val", "diode", "all", "val", (384, 512), 300.0,
                   _rows("""
vanilla  28.73 21 30.11 156.16 39.30 3.08 4.73 129.02 53.76 76.67 87.37
forward  32.58 28 30.54 181.53 39.09 3.05 4.77 128.88 55.17 76.86 87.21
backward 32.58 28 30.28 179.41 40.25 3.05 4.73 129.98 54.17 76.83 87.47
markov   35.64 31 30.16 188.45 40.10 3.12 4.80 129.31 54.04 76.04 86.76
local    35.08 32 29.69 148.91 37.68 2.98 4.66 126.96 56.08 77.34 87.96
full     35.64 33 29.93 150.76 39.28 3.06 4.73 130.39 53.26 76.40 87.15
""")),
        PaperTable("kitti", "Table IV: KITTI val", "kitti", "all", "val_selection", (192, 608), 80.0, _rows("""
vanilla  28.73 20 10.88 1.65 7.74 1.63 3.51 8.34 93.49 98.63 99.59
forward  32.34 25 10.61 1.67 9.02 1.77 3.54 9.99 92.66 98.68 99.61
backward 32.34 25 10.54 1.52 7.67 1.59 3.42 8.47 93.57 98.72 99.65
markov   35.28 27 10.72 1.85 8.24 1.62 3.38 8.28 93.19 98.75 99.69
local    35.08 27 10.53 2.21 9.92 1.77 3.34 9.68 92.36 98.87 99.71
full     35.28 28 10.64 1.81 8.25 1.60 3.30 8.47 93.75 98.81 99.68
""")),
    )
}


def table_for(dataset: str, scene_type: str = "all") -> PaperTable | None:
    """The paper's table of a dataset (and DIODE scene type), or None (csv has none)."""
    for table in TABLES.values():
        if table.dataset == dataset and (dataset != "diode" or table.scene_type == scene_type):
            return table
    return None
