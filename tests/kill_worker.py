"""Runs the export and SIGKILLs it, from inside, in the middle of writing one of its outputs.

    python tests/kill_worker.py saved_model|banet_float32.tflite|parity.json -- EXPORT ARGS...

Run by tests/test_export_kill.py. The process kills itself as a power cut or
an out-of-memory kill would: no exception, no `finally`, no atexit. For a
file, half of its bytes are in the temporary file beside it when the signal
lands; for the SavedModel, its temporary folder is fully written and not yet
renamed into place.
"""

from __future__ import annotations

import os
import signal
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf import fileio  # noqa: E402
from banet_tf.errors import run  # noqa: E402


def _die() -> None:
    sys.stdout.flush()
    sys.__stdout__.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def kill_during_file(name: str) -> None:
    """`fileio.write_bytes` of a file named `name` writes half of it, then the process is killed."""
    write_bytes = fileio.write_bytes

    def half_then_kill(path, data):
        if os.path.basename(path) != name:
            return write_bytes(path, data)
        with fileio.atomic_path(path) as tmp, open(tmp, "wb") as f:
            f.write(data[: len(data) // 2])
            f.flush()
            os.fsync(f.fileno())
            print(f"kill_worker: killed while writing {path}", flush=True)
            _die()

    fileio.write_bytes = half_then_kill


def kill_during_saved_model() -> None:
    """The SavedModel's folder is written out, then the process is killed before it is renamed into place."""
    import keras

    # `keras.export.ExportArchive()` makes the backend's subclass: patch the class that defines `write_out`.
    owner = next(c for c in type(keras.export.ExportArchive()).__mro__ if "write_out" in vars(c))
    write_out = owner.write_out

    def write_then_kill(self, filepath, *args, **kwargs):
        write_out(self, filepath, *args, **kwargs)
        print(f"kill_worker: killed with the SavedModel in {filepath}", file=sys.__stdout__, flush=True)
        _die()

    owner.write_out = write_then_kill


def main(argv) -> int:
    target, separator, *export_args = argv
    assert separator == "--", argv
    if target == "saved_model":
        kill_during_saved_model()
    else:
        kill_during_file(target)
    from banet_tf.deploy.export_cli import main as export

    return export(export_args)


if __name__ == "__main__":
    sys.exit(run(main, sys.argv[1:]))
