"""The description a BANet `.tflite` carries in its flatbuffer's `metadata`, written and read without TensorFlow.

The LiteRT schema (`Model.metadata`: a name and a buffer index) holds named
byte strings beside the graph; the interpreter ignores them. The export adds
one entry, `banet_tf`, whose buffer is UTF-8 JSON: the project version, the
variant and backbone, the input (size, layout, dtype, scale, zero point),
the output (units, max depth), the training data and the effective focal
length its images had, and which layers stay float. A device reads it with
`ai_edge_litert`'s own schema module and `flatbuffers`, both of which the
LiteRT wheel brings.

The entry also records `content_sha256`, the SHA-256 of the whole file
with the digest's own 64 hex digits read as zeros: adding it changes
nothing else, and any other byte that changes (a weight, a scale, the
graph, the description) no longer matches. `verified` checks it before a
runtime hands the bytes to LiteRT, which loads any flatbuffer that parses.
The check needs no parsing: the digest is found by its key, so a damaged
flatbuffer is refused for its content before anything reads its tables.
"""

from __future__ import annotations

import hashlib
import json
import struct

import flatbuffers
import numpy as np
from ai_edge_litert import schema_py_generated as schema

from banet_tf.errors import ModelFileError

METADATA_NAME = "banet_tf"
# The flatbuffer file identifier of a LiteRT model.
_IDENTIFIER = b"TFL3"
DIGEST_KEY = "content_sha256"
# How the digest appears in the entry's JSON (json.dumps's default separators), and what it is hashed as.
_DIGEST_PREFIX = f'"{DIGEST_KEY}": "'.encode()
_DIGEST_LENGTH = 64
_PLACEHOLDER = b"0" * _DIGEST_LENGTH
_HEX = frozenset(b"0123456789abcdef")
_MAX_METADATA = 64  # a converter writes one or two entries; more is a damaged count
DIGEST_MISMATCH = "its content does not match the digest its export recorded (the file is damaged or was changed)"


def _schema():
    return schema


def _model(content: bytes, source: str):
    schema = _schema()
    if len(content) < 8 or content[4:8] != _IDENTIFIER:
        raise ModelFileError(f"{source} is not a .tflite model (no TFL3 flatbuffer identifier)")
    return schema.Model.GetRootAs(content, 0)


def embed(content: bytes, description: dict, source: str = "the model") -> bytes:
    """`content` with `description` as its `banet_tf` metadata (an earlier `banet_tf` entry is replaced).

    Everything else in the flatbuffer is kept as it is: the graph, its
    buffers and any other metadata (the converter's `min_runtime_version`).
    """
    schema = _schema()
    _model(content, source)
    model = schema.ModelT.InitFromPackedBuf(bytearray(content), 0)
    description = {**description, DIGEST_KEY: _PLACEHOLDER.decode()}
    payload = json.dumps(description, sort_keys=True).encode()
    data = np.frombuffer(payload, np.uint8)
    earlier = next((m for m in (model.metadata or []) if _name(m.name) == METADATA_NAME), None)
    if earlier is not None:  # its buffer takes the new description, so that no old digest stays behind
        model.buffers[earlier.buffer].data = data
    else:
        buffer = schema.BufferT()
        buffer.data = data
        model.buffers = [*(model.buffers or []), buffer]
        entry = schema.MetadataT()
        entry.name = METADATA_NAME
        entry.buffer = len(model.buffers) - 1
        model.metadata = [*(model.metadata or []), entry]
    builder = flatbuffers.Builder(len(content) + len(payload) + 1024)
    builder.Finish(model.Pack(builder), file_identifier=_IDENTIFIER)
    sealed = bytearray(builder.Output())
    start = _digest_span(sealed)
    if start is None:
        raise ModelFileError(f"{source}: its {METADATA_NAME} metadata lost its {DIGEST_KEY} on the way in")
    sealed[start:start + _DIGEST_LENGTH] = _sha256(sealed, start).encode()
    return bytes(sealed)


def _sha256(content, start: int) -> str:
    """The SHA-256 of `content` with its digest's 64 digits, at `start`, read as zeros; nothing is copied."""
    view = memoryview(content)
    digest = hashlib.sha256(view[:start])
    digest.update(_PLACEHOLDER)
    digest.update(view[start + _DIGEST_LENGTH:])
    return digest.hexdigest()


def _digest_span(content) -> int | None:
    """Where the recorded digest's 64 digits start in `content`, or None when no digest is recorded.

    The first occurrence of its key is the digest: the entry's buffer lies in the file's first kilobytes.
    Another occurrence further on is content like any other, which the digest covers.
    """
    found = content.find(_DIGEST_PREFIX)
    return None if found < 0 else found + len(_DIGEST_PREFIX)


def verified(content: bytes, source: str = "the model") -> tuple[dict | None, bool]:
    """`(description, digest_holds)` of a `.tflite`'s content, its recorded digest checked first.

    `digest_holds` is True when the content matches the digest its export
    recorded, and False for a model with no `banet_tf` entry at all
    (converted elsewhere), which has nothing to check.

    Raises:
        ModelFileError: naming `source`, with `DIGEST_MISMATCH`, when the
            content does not match its digest, or when it has a `banet_tf`
            entry without one (so its digest was damaged or removed); or
            as `read` does.
    """
    start = _digest_span(content)
    if start is not None:
        recorded = content[start:start + _DIGEST_LENGTH]
        if len(recorded) < _DIGEST_LENGTH or not _HEX.issuperset(recorded) or \
                _sha256(content, start).encode() != recorded:
            raise ModelFileError(f"{source}: {DIGEST_MISMATCH}")
    description = read(content, source)
    if start is None and description is not None:
        raise ModelFileError(f"{source}: its {METADATA_NAME} metadata records no {DIGEST_KEY}, so {DIGEST_MISMATCH}; "
                             "a file exported before banet-tf recorded digests must be exported again")
    return description, start is not None


def _name(name) -> str:
    return name.decode() if isinstance(name, bytes) else (name or "")


def read(content: bytes, source: str = "the model") -> dict | None:
    """The `banet_tf` description of a `.tflite`'s content, or None when it has none.

    Raises:
        ModelFileError: naming `source`, when the content is no `.tflite` or
            its `banet_tf` entry is not the JSON object the export writes.
    """
    try:
        model = _model(content, source)
        raw = _metadata_bytes(model)
    except ModelFileError:
        raise
    except (struct.error, IndexError, ValueError, TypeError, OverflowError) as error:
        raise ModelFileError(f"{source}: not a readable .tflite flatbuffer (cut short or corrupt): {error}") from error
    if raw is not None:
        try:
            description = json.loads(raw.decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ModelFileError(f"{source}: its {METADATA_NAME} metadata is not JSON: {error}") from error
        if not isinstance(description, dict):
            raise ModelFileError(f"{source}: its {METADATA_NAME} metadata is not a JSON object")
        return description
    return None


def _metadata_bytes(model) -> bytes | None:
    """The buffer of the model's `banet_tf` metadata entry, or None when it has none."""
    if model.MetadataLength() > _MAX_METADATA:
        raise ValueError(f"it claims {model.MetadataLength()} metadata entries")
    for i in range(model.MetadataLength()):
        entry = model.Metadata(i)
        if _name(entry.Name()) != METADATA_NAME:
            continue
        buffer = model.Buffers(entry.Buffer())
        if buffer is None or not buffer.DataLength():
            raise ValueError(f"its {METADATA_NAME} metadata points to an empty buffer")
        return bytes(buffer.DataAsNumpy())
    return None


def read_file(path: str) -> dict | None:
    """`read` of the file at `path`, its digest checked (`verified`)."""
    with open(path, "rb") as f:
        return verified(f.read(), path)[0]


def summary(description: dict | None) -> str:
    """One line that says what model a description is, for the runtime's start-up message."""
    if description is None:
        return "no banet_tf metadata (converted elsewhere?): assuming RGB in [0, 255] and depth in metres"
    size = "x".join(str(d) for d in description.get("input", {}).get("size", [])) or "?"
    focal = description.get("training", {}).get("focal_px")
    camera = f", trained at focal {focal:.1f} px" if isinstance(focal, int | float) else ""
    output = description.get("output", {})
    scale = output.get("depth_scale")
    scaled = f" (x{scale:.4f} to match float32)" if isinstance(scale, int | float) else ""
    return (f"BANet-{description.get('variant', '?')} ({description.get('backbone', '?')}), "
            f"{description.get('format', '?')}, {size} input, depth in "
            f"{output.get('units', '?')} up to {output.get('max_depth')}{scaled}"
            f"{camera}, banet-tf {description.get('version', '?')}")
