"""The description a BANet `.tflite` carries in its flatbuffer's `metadata`, written and read without TensorFlow.

The LiteRT schema (`Model.metadata`: a name and a buffer index) holds named
byte strings beside the graph; the interpreter ignores them. The export adds
one entry, `banet_tf`, whose buffer is UTF-8 JSON: the project version, the
variant and backbone, the input (size, layout, dtype, scale, zero point),
the output (units, max depth), the training data and the effective focal
length its images had, and which layers stay float. A device reads it with
`ai_edge_litert`'s own schema module and `flatbuffers`, both of which the
LiteRT wheel brings.
"""

from __future__ import annotations

import json
import struct

import flatbuffers
import numpy as np
from ai_edge_litert import schema_py_generated as schema

from banet_tf.errors import ModelFileError

METADATA_NAME = "banet_tf"
# The flatbuffer file identifier of a LiteRT model.
_IDENTIFIER = b"TFL3"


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
    payload = json.dumps(description, sort_keys=True).encode()
    kept = [m for m in (model.metadata or []) if _name(m.name) != METADATA_NAME]
    buffer = schema.BufferT()
    buffer.data = np.frombuffer(payload, np.uint8)
    model.buffers = [*(model.buffers or []), buffer]
    entry = schema.MetadataT()
    entry.name = METADATA_NAME
    entry.buffer = len(model.buffers) - 1
    model.metadata = [*kept, entry]
    builder = flatbuffers.Builder(len(content) + len(payload) + 1024)
    builder.Finish(model.Pack(builder), file_identifier=_IDENTIFIER)
    return bytes(builder.Output())


def _name(name) -> str:
    return name.decode() if isinstance(name, bytes) else (name or "")


def read(content: bytes, source: str = "the model") -> dict | None:
    """The `banet_tf` description of a `.tflite`'s content, or None when it has none.

    Raises:
        ModelFileError: naming `source`, when the content is no `.tflite` or
            its `banet_tf` entry is not the JSON object the export writes.
    """
    model = _model(content, source)
    try:
        raw = _metadata_bytes(model)
    except (struct.error, IndexError, ValueError) as error:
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
    """`read` of the file at `path`."""
    with open(path, "rb") as f:
        return read(f.read(), path)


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
