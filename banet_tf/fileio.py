"""Atomic file writes: a file a run depends on is either whole or absent.

Each writer fills a temporary file in the destination folder and renames it
over the target, so a killed process never leaves a truncated file behind.
Uses numpy and the standard library only (the LiteRT runtime imports it).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import tempfile

import numpy as np

from banet_tf.errors import MissingFileError


@contextlib.contextmanager
def atomic_path(path: str):
    """Yields a temporary path next to `path`; renames it onto `path` on success."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    # Keep the real suffix last so that writers that choose a format by
    # extension (cv2.imwrite, keras' save) see the right one.
    base = os.path.basename(path)
    stem, dot, suffix = base.partition(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=f".tmp{dot}{suffix}", dir=folder)
    os.close(fd)
    # mkstemp creates the file private (0600); give it the mode a plain open() would.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# What `atomic_path` and a SavedModel's temporary folder are named while they are written (mkstemp's 8 characters).
_TEMPORARY = re.compile(r"^\.(.+\.[a-z0-9_]{8}\.tmp(\..*)?|saved_model\.[a-z0-9_]{8})$")


def remove_temporaries(folder: str) -> list[str]:
    """Removes what a killed writer left in `folder` (its temporary files and folders); returns their names.

    A process killed outright (SIGKILL, a power cut) runs no `finally`, so the
    temporary beside the file it was writing stays. The files under their
    final names are whole; this clears the rest, before a new run writes there.
    One writer per folder at a time: another's temporaries would go too.
    """
    if not os.path.isdir(folder):
        return []
    removed = []
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        if not _TEMPORARY.match(name) or os.path.islink(path):
            continue
        if os.path.isdir(path):
            shutil.rmtree(path)
        else:
            os.remove(path)
        removed.append(name)
    return removed


def write_bytes(path: str, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_text(path: str, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str, value) -> None:
    write_text(path, json.dumps(value, indent=2, sort_keys=False) + "\n")


def write_npy(path: str, array: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    write_bytes(path, buffer.getvalue())


def latest_run(runs_dir: str) -> str:
    """The run folder under `runs_dir` whose `best.keras` is newest."""
    if not os.path.isdir(runs_dir):
        raise MissingFileError(f"no runs folder {runs_dir}: train first (banet-fit, or python training/fit.py) "
                               "or pass --model")
    candidates = [os.path.join(runs_dir, name) for name in os.listdir(runs_dir)
                  if os.path.isfile(os.path.join(runs_dir, name, "best.keras"))]
    if not candidates:
        raise MissingFileError(f"no run under {runs_dir} has a best.keras: train first (banet-fit, or python "
                               "training/fit.py)")
    return max(candidates, key=lambda run: os.path.getmtime(os.path.join(run, "best.keras")))
