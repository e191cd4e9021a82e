"""Mutates one file many ways and reads each mutation with one of the project's readers, in this process.

    python tests/fuzz_worker.py READER ORIGINAL COUNT SEED OUT.jsonl

Run by tests/test_fuzz.py in a subprocess of its own, so that a crash (a
signal) is seen as such and names the mutation it happened on: every
outcome is written and flushed before the next mutation is read. Each
line is `{"i", "kind", "span", "outcome", "detail"}`:

- `same`: the reader gave the original's result;
- `error`: one of the project's errors (`BanetError`), whose message is in `detail`;
- `ignored`: a cache the reader refused to trust, saying so on stderr (the index cache only);
- `different`: a result that is not the original's;
- `exception`: any other exception, its type and message;
- `hang`: the reader took longer than the bound (`signal.alarm`).
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import struct
import sys
import tempfile
import zlib
from contextlib import redirect_stderr

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf.errors import BanetError  # noqa: E402

BOUND_S = 10


class Hang(Exception):
    pass


def _alarm(*_):
    raise Hang()


# --- Readers: each takes the path of a (mutated) file and returns a comparable result ---------------------------


def read_model(path):
    from banet_tf.runtime.litert import DepthModel

    model = DepthModel(path, threads=1)
    return model.predict(np.full((*model.input_size, 3), 100, np.uint8))


def read_image(path):
    from banet_tf.runtime.imaging import read_rgb

    return read_rgb(path)


def read_depth(path):
    from banet_tf.data.index import read_depth_file

    return read_depth_file(path)


def read_config(path):
    from banet_tf.training.options import resolve

    stderr = io.StringIO()
    try:
        with redirect_stderr(stderr):
            data, model, train, _ = resolve(["--config", path])
    except SystemExit as exit_:  # argparse's error: its last line is the message
        lines = stderr.getvalue().strip().splitlines()
        raise BanetError(f"exit {exit_.code}: {lines[-1] if lines else ''}") from None
    return (data.to_dict(), model.to_dict(), train.to_dict())


def read_calibration(path):
    from banet_tf.data.camera import kitti_calibration_fx

    return kitti_calibration_fx.__wrapped__(path)  # the file itself, not what the process cached for its path


def read_camera(path):
    from banet_tf.data.camera import CAMERA_FILE, read_camera

    folder = os.path.join(os.path.dirname(path), "camera_folder")
    os.makedirs(folder, exist_ok=True)
    os.replace(path, os.path.join(folder, CAMERA_FILE))
    return read_camera(folder)


def read_index_cache(path):
    from banet_tf.data import index_cache

    key = json.loads(os.environ["FUZZ_CACHE_KEY"])
    stderr = io.StringIO()
    with redirect_stderr(stderr):
        entries, written_ns = index_cache.load(path, key)
    if not entries and "warning: ignoring the index cache" in stderr.getvalue():
        return "ignored"
    return entries, written_ns


READERS = {"model": read_model, "png": read_image, "jpeg": read_image, "depth_png": read_depth,
           "npy": read_depth, "yaml": read_config, "calibration": read_calibration, "camera": read_camera,
           "index_cache": read_index_cache}


# --- Mutations ----------------------------------------------------------------------------------------------


def _png_with_size(content: bytes, width: int, height: int, crc: bool) -> bytes:
    ihdr = bytearray(content[12:29])
    ihdr[4:12] = struct.pack(">II", width, height)
    check = struct.pack(">I", zlib.crc32(bytes(ihdr))) if crc else content[29:33]
    return content[:12] + bytes(ihdr) + check + content[33:]


def _jpeg_with_size(content: bytes, width: int, height: int) -> bytes:
    at = 2
    while at + 4 < len(content):
        marker, length = content[at + 1], struct.unpack(">H", content[at + 2:at + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return content[:at + 5] + struct.pack(">HH", height, width) + content[at + 9:]
        at += 2 + length
    raise ValueError("no frame header")


def _npy_with_shape(content: bytes, shape: str) -> bytes:
    header_length = struct.unpack("<H", content[8:10])[0]
    header = content[10:10 + header_length].decode("latin1")
    changed = re.sub(r"'shape': \([^)]*\)", f"'shape': {shape}", header).rstrip()
    changed = changed.ljust(header_length - 1)[:header_length - 1] + "\n"  # the header keeps its length
    return content[:10] + changed.encode("latin1") + content[10 + header_length:]


def _number_changed(content: bytes, rng, value: bytes) -> bytes:
    numbers = list(re.finditer(rb"-?\d+(\.\d+)?(e[+-]?\d+)?", content))
    if not numbers:
        return content + value
    found = numbers[int(rng.integers(len(numbers)))]
    return content[:found.start()] + value + content[found.end():]


def header_mutations(reader: str, content: bytes, rng) -> list[tuple[str, bytes]]:
    """Headers that claim huge or zero sizes, for the formats that have them; numbers made huge or zero in text."""
    sizes = [(0, 10), (10, 0), (60000, 60000), (2**31 - 1, 2**31 - 1), (0, 0), (65535, 65535)]
    if reader in ("png", "depth_png"):
        return [(f"header {w}x{h} crc={crc}", _png_with_size(content, w, h, crc)) for w, h in sizes
                for crc in (True, False)]
    if reader == "jpeg":
        return [(f"header {w}x{h}", _jpeg_with_size(content, min(w, 65535), min(h, 65535))) for w, h in sizes]
    if reader == "npy":
        return [(f"shape {shape}", _npy_with_shape(content, shape))
                for shape in ("(0, 0)", "(100000, 100000)", "(3000000000, 3000000000)", "(1,)", "(4, 8, 2)",
                              "(1, 1)", "()")]
    if reader == "model":
        big = bytearray(content)
        big[0:4] = struct.pack("<I", 0xFFFFFFF0)
        zero = bytearray(content)
        zero[0:4] = b"\0\0\0\0"
        return [("root offset huge", bytes(big)), ("root offset zero", bytes(zero))]
    values = [b"0", b"-1", b"1e308", b"99999999999999999999", b"nan", b"-0.0", b"1e-320"]
    return [(f"number -> {v.decode()}", _number_changed(content, rng, v)) for v in values for _ in range(2)]


def mutations(reader: str, content: bytes, count: int, seed: int):
    """`count` mutations of `content`: `(kind, span, mutated bytes)`, the span being the bytes it touched."""
    rng = np.random.default_rng(seed)
    out = [(kind, [0, 64], data) for kind, data in header_mutations(reader, content, rng)]
    n = len(content)
    while len(out) < count:
        choice = len(out) % 4
        if choice == 0:  # flip 1 to 20 bytes
            changed = bytearray(content)
            positions = rng.choice(n, size=int(rng.integers(1, 21)), replace=False)
            for p in positions:
                changed[p] ^= int(rng.integers(1, 256))
            out.append(("flip", [int(positions.min()), int(positions.max()) + 1], bytes(changed)))
        elif choice == 1:  # cut short
            at = int(rng.integers(0, n))
            out.append(("truncate", [at, n], content[:at]))
        elif choice == 2:  # bytes inserted
            at, extra = int(rng.integers(0, n + 1)), rng.integers(0, 256, int(rng.integers(1, 65)), np.uint8)
            out.append(("insert", [at, at], content[:at] + extra.tobytes() + content[at:]))
        else:  # a span removed
            at = int(rng.integers(0, n))
            end = min(n, at + int(rng.integers(1, 65)))
            out.append(("delete", [at, end], content[:at] + content[end:]))
    return out[:count]


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape and \
            a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def main(argv) -> int:
    reader_name, original, count, seed, out = argv[0], argv[1], int(argv[2]), int(argv[3]), argv[4]
    reader = READERS[reader_name]
    with open(original, "rb") as f:
        content = f.read()
    suffix = os.path.splitext(original)[1]
    signal.signal(signal.SIGALRM, _alarm)
    with tempfile.TemporaryDirectory() as folder:
        first = os.path.join(folder, "original" + suffix)
        with open(first, "wb") as f:
            f.write(content)
        expected = reader(first)
        with open(out, "w") as log:
            for i, (kind, span, data) in enumerate(mutations(reader_name, content, count, seed)):
                path = os.path.join(folder, f"mutation{i}{suffix}")
                with open(path, "wb") as f:
                    f.write(data)
                signal.alarm(BOUND_S)
                try:
                    result = reader(path)
                    outcome, detail = ("same", "") if _equal(result, expected) else (
                        ("ignored", "") if isinstance(result, str) and result == "ignored" else ("different", ""))
                except BanetError as error:
                    outcome, detail = "error", str(error)
                except Hang:
                    outcome, detail = "hang", f"over {BOUND_S} s"
                except Exception as error:  # noqa: BLE001 (what the test must see)
                    outcome, detail = "exception", f"{type(error).__name__}: {error}"
                finally:
                    signal.alarm(0)
                record = {"i": i, "kind": kind, "span": span, "outcome": outcome, "detail": detail[:400],
                          "path": os.path.basename(path)}
                log.write(json.dumps(record) + "\n")
                log.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
