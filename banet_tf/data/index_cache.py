"""The validated index of a split, kept on disk so that a second look at a dataset costs a `stat` per file.

`banet_tf.data.index.validate` checks each sample's files once; the result
(the sample with its array locations, its sizes, or why it is bad) is kept
here with each file's size and modification time. On the next look, a sample
whose files all have the same size and mtime is taken from the cache; a sample
with an added, removed or changed file is checked again (and so is one whose
files changed just before the cache was written, `trusted`), and the cache is
rewritten. A cache that cannot be read, that an other version of the
project wrote, or whose content no longer matches the SHA-256 it was written
with (a changed byte that still parses), is ignored with a one-line warning
and never trusted.

Where: `$BANET_CACHE_DIR/index/`, else `$XDG_CACHE_HOME/banet_tf/index/`, else
`~/.cache/banet_tf/index/`, one JSON file per (dataset, split, split folder,
validation level); what a layout option changes (a path, the depth range, the
focal length) is part of each sample's cached identity. `BANET_INDEX_CACHE=0` turns it off.
Written atomically (`banet_tf.fileio`), by one process: the chief of a
multi-worker run (`index_dataset(write_cache=...)`).

The standard library only.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time

from banet_tf import fileio

# Bumped whenever what a cached entry means changes (its fields, or what validation checks, or the file's form).
VERSION = 2
# Files modified this shortly before the cache was written are checked again (`trusted`).
RACY_NS = 2_000_000_000


def enabled() -> bool:
    return os.environ.get("BANET_INDEX_CACHE", "1").strip().lower() not in ("0", "false", "no", "off")


def cache_folder() -> str:
    if os.environ.get("BANET_CACHE_DIR"):
        return os.path.join(os.environ["BANET_CACHE_DIR"], "index")
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "banet_tf", "index")


def cache_path(key: dict) -> str:
    """The cache file of one index, named by the hash of what identifies it."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]
    label = f"{key.get('dataset', 'index')}_{key.get('split', '')}".replace("/", "_")  # DIODE's "train/indoors"
    return os.path.join(cache_folder(), f"{label}_{digest}.json")


def signature(paths) -> list | None:
    """`[[path, size, mtime_ns], ...]` of a sample's files; None when one is missing (checked again)."""
    out = []
    for path in paths:
        if path is None:
            continue
        try:
            stat = os.stat(path)
        except OSError:
            return None
        out.append([path, stat.st_size, stat.st_mtime_ns])
    return out


def _warn(path: str, why: str) -> None:
    print(f"warning: ignoring the index cache {path}: {why}; every file is checked again", file=sys.stderr,
          flush=True)


def trusted(files: list, written_ns: int) -> bool:
    """Whether a cached entry may stand for files of these sizes and mtimes.

    A file modified within `RACY_NS` before the cache was written could change
    again within the file system's timestamp granularity without its mtime
    moving; like git's racy-index rule, such an entry is checked again.
    """
    return all(mtime < written_ns - RACY_NS for _, _, mtime in files)


def load(path: str, key: dict) -> tuple[dict, int]:
    """`({sample name: entry}, written_ns)` of a cache file; `({}, 0)` if absent, corrupt or foreign.

    The file is the SHA-256 of its JSON on the first line, then the JSON: the digest is checked on the bytes
    before they are parsed, so a changed value that still parses is not trusted.
    """
    if not os.path.isfile(path):
        return {}, 0
    try:
        with open(path, "rb") as f:
            digest, _, body = f.read().partition(b"\n")
        if hashlib.sha256(body).hexdigest().encode() != digest:
            _warn(path, "its content does not match the digest it was written with (damaged, changed, or an "
                        "older version's)")
            return {}, 0
        content = json.loads(body)
        if not isinstance(content, dict) or "version" not in content:
            raise ValueError("not an index cache")
        if content["version"] != VERSION:
            _warn(path, f"written by index cache version {content['version']}, this is version {VERSION}")
            return {}, 0
        if content.get("key") != key:
            _warn(path, "it describes another index")
            return {}, 0
        entries, written_ns = content["entries"], content["written_ns"]
        if not isinstance(entries, dict) or not isinstance(written_ns, int):
            raise ValueError("entries is not a mapping, or written_ns not an integer")
        return entries, written_ns
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as error:  # JSONDecodeError: a ValueError
        _warn(path, f"unreadable ({type(error).__name__}: {error})")
        return {}, 0


def save(path: str, key: dict, entries: dict) -> None:
    content = {"version": VERSION, "key": key, "written_ns": time.time_ns(), "entries": entries}
    body = (json.dumps(content, separators=(",", ":")) + "\n").encode()
    fileio.write_bytes(path, hashlib.sha256(body).hexdigest().encode() + b"\n" + body)


def as_json(value):
    """A validation result's dataclasses as plain JSON values."""
    return None if value is None else dataclasses.asdict(value)
