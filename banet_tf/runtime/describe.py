"""`python -m banet_tf.runtime.describe MODEL.tflite`: what a `.tflite` is, without TensorFlow.

Prints the model's `banet_tf` metadata (`banet_tf.runtime.metadata`), its
input and output tensors (shape, dtype, scale and zero point), its
operators by count, and whether its content matches the digest its export
recorded (a file that does not is refused, as the runtime refuses it).
`--json` prints the same as one JSON object. A model without the metadata
is described from its graph alone, with a warning.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from banet_tf.commands import prog
from banet_tf.errors import ModelFileError, run
from banet_tf.runtime import metadata
from banet_tf.runtime.litert import interpreter_of, op_counts, tensor_summary
from banet_tf.runtime.metadata import summary


def describe(path: str) -> dict:
    """`{"path", "size_bytes", "metadata", "digest", "input", "output", "ops"}` of a `.tflite` file.

    `digest` is "holds" when the content matches the digest its export
    recorded, "none recorded" for a model converted elsewhere.

    Raises:
        ModelFileError: naming the file, when it is missing, not a loadable
            `.tflite`, or does not match its recorded digest.
    """
    if not os.path.isfile(path):
        raise ModelFileError(f"model file not found: {path}")
    with open(path, "rb") as f:
        content = f.read()
    description, holds = metadata.verified(content, path)
    try:
        interpreter = interpreter_of(model_content=content)
    except (ValueError, RuntimeError) as error:
        raise ModelFileError(f"{path} is not a loadable .tflite model: {error}") from error
    ops = op_counts(interpreter)
    return {"path": path, "size_bytes": len(content), "metadata": description,
            "digest": "holds" if holds else "none recorded",
            "input": [{"name": d["name"], **tensor_summary(d)} for d in interpreter.get_input_details()],
            "output": [{"name": d["name"], **tensor_summary(d)} for d in interpreter.get_output_details()],
            "ops": dict(sorted(ops.items(), key=lambda item: (-item[1], item[0])))}


def format_description(info: dict) -> str:
    """The text `describe`'s command line prints."""
    lines = [f"{info['path']} ({info['size_bytes'] / 1e6:.2f} MB)", f"  {summary(info['metadata'])}",
             f"  content digest: {info['digest']}" + (" (SHA-256, as its export recorded it)"
                                                     if info["digest"] == "holds" else "")]
    for key, value in sorted((info["metadata"] or {}).items()):
        lines.append(f"  {key}: {json.dumps(value, sort_keys=True)}")
    for role in ("input", "output"):
        for t in info[role]:
            quantization = f", scale {t['scale']:g}, zero point {t['zero_point']}" if t["scale"] else ""
            lines.append(f"  {role} {t['name']}: {'x'.join(map(str, t['shape']))} {t['dtype']}{quantization}")
    total = sum(info["ops"].values())
    lines.append(f"  {total} operators: " + ", ".join(f"{name} {count}" for name, count in info["ops"].items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=prog("python -m banet_tf.runtime.describe"),
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", metavar="MODEL.tflite", help="one or more .tflite files")
    parser.add_argument("--json", action="store_true", help="print one JSON object per model instead of text")
    args = parser.parse_args(argv)
    for path in args.models:
        info = describe(path)
        if info["metadata"] is None:
            print(f"warning: {path} has no banet_tf metadata; described from its graph alone", file=sys.stderr)
        print(json.dumps(info, sort_keys=True) if args.json else format_description(info))
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
