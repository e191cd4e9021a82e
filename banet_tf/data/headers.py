"""What a depth dataset's files hold, read from their headers: PNG size and bit depth, `.npy` layout.

A few hundred bytes per file, so that an index of tens of thousands of
samples is checked quickly (`banet_tf.data.index`), and never an unpickling:
an object array is refused. The standard library and numpy only.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
import tokenize
import zipfile

import numpy as np

_NPY_DTYPES = {"<f4": "float32", "<f8": "float64", "|u1": "uint8", "|b1": "bool", "<u2": "uint16"}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


@dataclasses.dataclass(frozen=True)
class ArrayFile:
    """Where the raw array of a `.npy` (or an uncompressed `.npz` member) lies in its file.

    Args:
        path: The file.
        offset: Byte offset of the array data.
        dtype: One of the supported dtype names (`float32`, `uint16`, ...).
        shape: The array's shape.
    """

    path: str
    offset: int
    dtype: str
    shape: tuple[int, ...]


def png_header(path: str) -> tuple[int, int, int, int]:
    """`(height, width, bit_depth, colour_type)` of a PNG from its IHDR chunk; checks the trailer.

    Raises:
        ValueError: not a PNG, or truncated (no IEND chunk at the end).
    """
    with open(path, "rb") as f:
        return png_header_of(f)


def png_header_of(f) -> tuple[int, int, int, int]:
    """`png_header` of a file already open (binary), read from its start and its end."""
    f.seek(0)
    head = f.read(33)
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError("not a PNG file (bad signature or header)")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    f.seek(0, os.SEEK_END)
    size = f.tell()
    f.seek(max(0, size - 12))
    if not f.read(12).endswith(_PNG_IEND):
        raise ValueError(f"truncated PNG: no IEND chunk at the end of its {size} bytes")
    return height, width, bit_depth, colour_type


def array_file(path: str) -> ArrayFile:
    """Locates the array data of a `.npy`, or of the array in an uncompressed `.npz`.

    Never unpickles: an object array is refused, since loading it would run code.

    Raises:
        ValueError: pickled objects, unsupported dtype or layout, a compressed
            `.npz`, or a file shorter than its header says.
    """
    if path.endswith(".npz"):
        with zipfile.ZipFile(path) as archive:
            members = [m for m in archive.infolist() if m.filename.endswith(".npy")]
            names = [m.filename[:-4] for m in members]
            if not members:
                raise ValueError("no array inside the .npz")
            if len(members) > 1 and "depth" not in names and "mask" not in names:
                raise ValueError(f"several arrays {names} in the .npz and none named 'depth' or 'mask'")
            member = members[names.index("depth")] if "depth" in names else (
                members[names.index("mask")] if "mask" in names else members[0])
            if member.compress_type != zipfile.ZIP_STORED:
                raise ValueError(
                    f"array {member.filename!r} is compressed (np.savez_compressed); save it with np.savez "
                    "or as .npy so that it can be read without decompressing"
                )
        with open(path, "rb") as f:
            f.seek(member.header_offset)
            local = f.read(30)
            if local[:4] != b"PK\x03\x04":
                raise ValueError("corrupt .npz: bad local file header")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            start = member.header_offset + 30 + name_len + extra_len
            return _npy_header(path, start, member.file_size)
    return _npy_header(path, 0, os.path.getsize(path))


def _npy_header(path: str, start: int, length: int) -> ArrayFile:
    with open(path, "rb") as f:
        f.seek(start)
        try:
            version = np.lib.format.read_magic(f)
            readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in readers:
                raise ValueError(f"unsupported .npy format version {version}")
            shape, fortran_order, dtype = readers[version](f)
        except (ValueError, SyntaxError, TypeError, RecursionError, tokenize.TokenError) as error:
            # numpy reads the header with ast.literal_eval: a damaged one fails in any of these ways
            raise ValueError(f"not a valid .npy array ({type(error).__name__}: {error})") from None
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(
            "holds pickled Python objects (dtype=object); refused, since loading it would run code"
        )
    if fortran_order:
        raise ValueError("Fortran-ordered array; save it C-ordered (np.ascontiguousarray)")
    name = _NPY_DTYPES.get(dtype.str)
    if name is None:
        raise ValueError(f"unsupported dtype {dtype} (supported: {', '.join(sorted(set(_NPY_DTYPES.values())))})")
    expected = math.prod(int(s) for s in shape) * dtype.itemsize
    if start + length - offset != expected:
        raise ValueError(f"{'truncated' if start + length - offset < expected else 'too long'}: the header "
                         f"promises {expected} bytes of data, the file has {start + length - offset}")
    return ArrayFile(path=path, offset=offset, dtype=name, shape=tuple(int(s) for s in shape))


def load_array(info: ArrayFile) -> np.ndarray:
    """The (h, w) array that `info` locates."""
    with open(info.path, "rb") as f:
        f.seek(info.offset)
        count = int(np.prod(info.shape))
        data = np.fromfile(f, dtype=np.dtype(info.dtype), count=count)
    return data.reshape(info.shape[:2])
