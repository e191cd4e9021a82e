"""The index of a dataset: which files make up each sample, checked before training.

Building an index finds the files, pairs each image with its depth (and
mask), and validates every file, so that a bad download fails at once with the
file and the reason, not hours into training. A pipeline is then built from
the index (`banet_tf.data.pipeline`).

Two levels of validation:

- `"headers"` reads what identifies a file: the PNG header and trailer
  (size, bit depth, truncation) and the `.npy` header (dtype, shape, size),
  and the values of a `.npy`/`.npz` depth array (NaN, inf, negative), which
  are a raw read with no decoding. It catches missing counterparts,
  truncated PNGs, 8-bit depth PNGs, size mismatches, pickled arrays and bad
  depth arrays while reading a few hundred bytes per PNG. This is the default
  for training, evaluation and export: an 86,000-sample KITTI split is
  checked in seconds. What it cannot see, a PNG corrupt inside its data,
  stops the input pipeline (`banet_tf.data.pipeline`).
- `"full"` also decodes every file and measures the depth (density, range),
  as `python -m banet_tf.data.check` does.

Either way the result is cached per file (`banet_tf.data.index_cache`): a
second look re-checks only the files whose size or mtime changed.

numpy, cv2 and the standard library only: no TensorFlow.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import sys
import time

from banet_tf import fileio
from banet_tf.data import index_cache
from banet_tf.data.headers import ArrayFile
from banet_tf.data.sample_files import (  # noqa: F401 (the samples and their errors import from here too)
    BadSample,
    DatasetError,
    DatasetFileError,
    Sample,
    SampleStats,
    inspect_sample,
    read_depth,
    read_depth_file,
    read_mask,
)

VALIDATION_LEVELS = ("full", "headers")


@dataclasses.dataclass
class DatasetIndex:
    """The validated samples of one split, and the bad ones that were skipped."""

    dataset: str
    split: str
    root: str
    samples: list[Sample]
    bad: list[BadSample] = dataclasses.field(default_factory=list)
    stats: list[SampleStats] = dataclasses.field(default_factory=list)

    def __len__(self):
        return len(self.samples)

    def describe(self) -> str:
        text = f"{self.dataset} {self.split}: {len(self.samples)} samples under {self.root}"
        if self.bad:
            text += f", {len(self.bad)} bad sample(s) skipped"
        return text

    def head(self, n: int | None) -> DatasetIndex:
        """The first `n` samples (all of them when `n` is None or covers the split)."""
        if n is None or n >= len(self.samples):
            return self
        if n < 1:
            raise ValueError(f"cannot keep {n} samples of {self.dataset} {self.split}: give a positive count")
        return dataclasses.replace(self, samples=self.samples[:n], stats=self.stats[:n])

    def write_bad_list(self, path: str) -> None:
        """Writes the skipped samples as JSON lines of `{"file", "reason"}`, atomically."""
        fileio.write_text(path, "".join(json.dumps(dataclasses.asdict(b)) + "\n" for b in self.bad))




class Progress:
    """Prints `label: done/total (pct) ETA` to stderr at most every `interval_s` seconds."""

    def __init__(self, label: str, total: int, interval_s: float = 2.0, stream=None):
        self.label, self.total, self.interval_s = label, total, interval_s
        self.stream = stream or sys.stderr
        self.start = self.last = time.perf_counter()
        self.done = 0

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.perf_counter()
        if now - self.last >= self.interval_s or self.done == self.total:
            self.last = now
            elapsed = now - self.start
            eta = elapsed / max(self.done, 1) * (self.total - self.done)
            pct = 100.0 * self.done / max(self.total, 1)
            print(f"\r{self.label}: {self.done}/{self.total} ({pct:.0f}%), ETA {eta:.0f} s",
                  end="\n" if self.done == self.total else "", file=self.stream, flush=True)


def _from_cache(candidate: Sample, entry: dict):
    """The cached validation result of an unchanged sample."""
    if entry["bad"] is not None:
        return candidate, None, BadSample(**entry["bad"])
    arrays = {}
    for field in ("depth_array", "mask_array"):
        value = entry["arrays"][field]
        arrays[field] = None if value is None else ArrayFile(**{**value, "shape": tuple(value["shape"])})
    stats = entry["stats"]
    for field in ("image_size", "depth_size"):
        if stats[field] is not None:
            stats = {**stats, field: tuple(stats[field])}
    return dataclasses.replace(candidate, **arrays), SampleStats(**stats), None


def _cache_entry(identity: list, files: list, result) -> dict:
    sample, stats, problem = result
    return {"candidate": identity, "files": files, "bad": index_cache.as_json(problem),
            "stats": index_cache.as_json(stats),
            "arrays": None if problem else {"depth_array": index_cache.as_json(sample.depth_array),
                                            "mask_array": index_cache.as_json(sample.mask_array)}}


def validate(dataset: str, split: str, root: str, candidates: list[Sample], missing: list[BadSample],
             level: str = "headers", skip_bad: bool = False, workers: int | None = None,
             progress: bool = True, cache: bool = True, write_cache: bool = True) -> DatasetIndex:
    """Validates candidate samples and builds the index.

    Args:
        dataset, split, root: What is indexed, for messages.
        candidates: Samples whose files were found by the layout's rules.
        missing: Samples already known to be bad (e.g. a missing counterpart).
        level: `"headers"` or `"full"` (see the module docstring).
        skip_bad: Leave bad samples out (they are listed in `index.bad`)
            instead of raising.
        cache: Take unchanged samples from the index cache
            (`banet_tf.data.index_cache`; also off with `BANET_INDEX_CACHE=0`).
        write_cache: Write the cache back when something changed (False on
            the workers of a multi-worker run but its chief).

    Raises:
        DatasetError: a bad sample when `skip_bad` is False (naming its file
            and the reason, and how many others are bad), or no samples at all.
    """
    if level not in VALIDATION_LEVELS:
        raise ValueError(f"Unknown validation level {level!r}. Valid levels: {', '.join(VALIDATION_LEVELS)}.")
    workers = workers or min(8, 2 * (os.cpu_count() or 1))
    full = level == "full"
    use_cache = cache and index_cache.enabled()
    key = {"dataset": dataset, "split": split, "root": os.path.abspath(root), "level": level}
    cache_file = index_cache.cache_path(key) if use_cache else None
    cached, written_ns = index_cache.load(cache_file, key) if use_cache else ({}, 0)
    # Each candidate's identity and files' (size, mtime) are taken before any check, so that a file
    # changed while it is read is checked again next time.
    identities = [[c.image, c.depth, c.mask, c.max_depth_m, c.focal_px] for c in candidates]
    files = [index_cache.signature((c.image, c.depth, c.mask)) if use_cache else None for c in candidates]
    results: list = [None] * len(candidates)
    todo = []
    for i, candidate in enumerate(candidates):
        entry = cached.get(candidate.name)
        if files[i] is not None and entry is not None and entry.get("files") == files[i] \
                and entry.get("candidate") == identities[i] and index_cache.trusted(files[i], written_ns):
            try:
                results[i] = _from_cache(candidate, entry)
                continue
            except (KeyError, TypeError, AttributeError):  # a malformed entry: checked again
                pass
        todo.append(i)
    tracker = Progress(f"validating {dataset} {split}", len(todo)) if progress and len(todo) > 200 else None
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        for i, result in zip(todo, pool.map(lambda i: inspect_sample(candidates[i], full), todo), strict=True):
            results[i] = result
            if tracker:
                tracker.update()
    if use_cache and write_cache and (todo or len(cached) != len(candidates)):
        entries = {c.name: _cache_entry(identities[i], files[i], results[i])
                   for i, c in enumerate(candidates) if files[i] is not None}
        try:
            index_cache.save(cache_file, key, entries)
        except OSError as error:
            print(f"warning: cannot write the index cache {cache_file}: {error}", file=sys.stderr, flush=True)
    return _index_of(dataset, split, root, results, missing, skip_bad)


def _index_of(dataset: str, split: str, root: str, results: list, missing: list[BadSample],
              skip_bad: bool) -> DatasetIndex:
    """The index of the checked samples' `(sample, stats, problem)`; a DatasetError for a bad one (unless
    `skip_bad`) or for no usable sample."""
    samples, stats, bad = [], [], list(missing)
    for sample, sample_stats, problem in results:
        if problem is None:
            samples.append(sample)
            stats.append(sample_stats)
        else:
            bad.append(problem)
    bad.sort(key=lambda b: b.file)
    if bad and not skip_bad:
        first = bad[0]
        others = f" ({len(bad) - 1} more bad sample(s); pass --skip-bad to skip and list them)" if len(bad) > 1 else (
            " (pass --skip-bad to skip and list it)")
        raise DatasetError(f"{dataset} {split}: bad sample {first.file}: {first.reason}{others}")
    if not samples:
        raise DatasetError(f"{dataset} {split}: no usable samples under {root}" + (
            f" ({len(bad)} bad)" if bad else ""))
    return DatasetIndex(dataset=dataset, split=split, root=root, samples=samples, bad=bad, stats=stats)


def require_folder(path: str, dataset: str, what: str) -> None:
    """Fails with a message that says what the folder should hold."""
    if not os.path.isdir(path):
        raise DatasetError(f"{dataset}: folder not found: {path} (expected {what})")
