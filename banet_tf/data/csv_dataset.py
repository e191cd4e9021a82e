"""A user's own RGB-D data, listed in CSV files.

Each row is `image,depth[,mask[,fx]]`; a first row of exactly those names is
a header. `fx` is the image's focal length in pixels, which the model records
so that its depth can be rescaled for another camera (`banet_tf.data.camera`);
leave the mask cell empty to give fx without a mask. Depth is a 16-bit PNG (metres x 256, 0 = none), a `.npy` or an
uncompressed `.npz` in metres; the optional mask is a PNG, `.npy` or `.npz`
(nonzero = valid). Relative paths resolve against the CSV's folder.

`data_root` is either one `.csv` file (its split is named after the file) or a
folder holding `<split>.csv` files (`train.csv`, `val.csv`, ...).
"""

from __future__ import annotations

import os

from banet_tf.data.camera import parse_fx
from banet_tf.data.index import BadSample, DatasetError, DatasetFileError, DatasetIndex, Sample, validate
from banet_tf.textfiles import csv_rows

COLUMNS = ("image", "depth", "mask", "fx")


def csv_path(data_root: str, split: str | None) -> str:
    """The CSV file of a split: `data_root` itself if it is a `.csv`, else `<data_root>/<split>.csv`."""
    if data_root.lower().endswith(".csv"):
        if not os.path.isfile(data_root):
            raise DatasetError(f"csv: file not found: {data_root}")
        return data_root
    if not os.path.isdir(data_root):
        raise DatasetError(f"csv: data root not found: {data_root} (expected a .csv file or a folder of <split>.csv)")
    path = os.path.join(data_root, f"{split or 'train'}.csv")
    if not os.path.isfile(path):
        found = sorted(f for f in os.listdir(data_root) if f.endswith(".csv"))
        raise DatasetError(f"csv: no {os.path.basename(path)} in {data_root} "
                           f"(found: {', '.join(found) or 'no .csv files'})")
    return path


def index_csv(data_root: str, split: str | None = None, max_depth_m: float = 80.0, validation: str = "headers",
              skip_bad: bool = False, progress: bool = True, write_cache: bool = True) -> DatasetIndex:
    """Indexes the samples listed in a CSV file.

    Raises:
        DatasetError: a missing file, an empty CSV, rows with missing
            columns (naming the row), or a bad sample.
    """
    path = csv_path(data_root, split)
    split = split or os.path.splitext(os.path.basename(path))[0]
    base = os.path.dirname(os.path.abspath(path))
    rows = csv_rows(path, DatasetFileError)
    if rows and [c.strip().lower() for c in rows[0][1]] in [list(COLUMNS[:k]) for k in (2, 3, 4)]:
        rows = rows[1:]
    if not rows:
        raise DatasetError(f"csv: {path} lists no samples (expected rows image,depth[,mask[,fx]])")
    problems = [f"row {n}: {len(row)} column(s) {row}" for n, row in rows if len(row) not in (2, 3, 4)]
    if problems:
        raise DatasetFileError(
            f"csv: {path} has rows without the columns image,depth[,mask[,fx]]: {'; '.join(problems[:5])}"
            + (f" and {len(problems) - 5} more" if len(problems) > 5 else "")
        )

    def resolve(cell):
        cell = cell.strip()
        return os.path.normpath(cell if os.path.isabs(cell) else os.path.join(base, cell))

    candidates, missing = [], []
    for n, row in rows:
        image, depth = resolve(row[0]), resolve(row[1])
        mask = resolve(row[2]) if len(row) >= 3 and row[2].strip() else None
        fx = parse_fx(row[3], f"{path} row {n}") if len(row) == 4 and row[3].strip() else None
        absent = [p for p in (image, depth, mask) if p is not None and not os.path.isfile(p)]
        if absent:
            missing.append(BadSample(absent[0], f"listed in {path} row {n} but does not exist"))
            continue
        candidates.append(Sample(f"row{n}", image, depth, mask, max_depth_m=max_depth_m, focal_px=fx))
    return validate("csv", split, path, candidates, missing, validation, skip_bad, progress=progress,
                    write_cache=write_cache)
