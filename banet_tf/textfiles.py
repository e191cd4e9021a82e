"""Text files that people write or copy around: configs, camera and calibration files, CSV lists, JSON records.

Each reader here turns every way such a file can be broken into one error
that names the file and the position: bytes that are not UTF-8 (the byte
offset), a YAML or JSON syntax error (line and column), a CSV row the
`csv` module cannot split (the line). The caller picks the error class
(a config is a `ConfigError`, a dataset's file a `DatasetFileError`), so
the entry script prints it as one `error:` line and exits 2.

The standard library, and PyYAML for YAML (imported where a YAML file is
read: the device runtime reads no YAML).
"""

from __future__ import annotations

import csv
import json
import os

from banet_tf.errors import BanetError, ConfigError

# Longer than any line a config, calibration or CSV list holds; a longer one is a wrong file, not a long row.
MAX_TEXT_BYTES = 64 * 1024 * 1024


def read_text(path: str, error: type[BanetError] = ConfigError) -> str:
    """The UTF-8 text of `path`.

    Raises:
        `error`: naming the file, when it is over `MAX_TEXT_BYTES` or not UTF-8 (with the first bad byte's offset).
        OSError: when it cannot be opened.
    """
    size = os.path.getsize(path)
    if size > MAX_TEXT_BYTES:
        raise error(f"{path}: {size} bytes is not a text file this project reads (at most {MAX_TEXT_BYTES})")
    with open(path, "rb") as f:
        data = f.read()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as decode:
        line = data.count(b"\n", 0, decode.start) + 1
        raise error(f"{path}:{line}: not UTF-8 text (byte {decode.start} is 0x{data[decode.start]:02x})") from None


def parse_json(text: str, path: str, error: type[BanetError] = ConfigError):
    """`json.loads(text)`; a syntax error becomes `error` with the file, line and column."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as syntax:
        raise error(f"{path}:{syntax.lineno}:{syntax.colno}: not valid JSON: {syntax.msg}") from None
    except RecursionError:
        raise error(f"{path}: not valid JSON: nested too deeply") from None


def parse_yaml(text: str, path: str, error: type[BanetError] = ConfigError):
    """`yaml.safe_load(text)`; a syntax error becomes `error` with the file, line and column."""
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.MarkedYAMLError as syntax:
        mark = syntax.problem_mark or syntax.context_mark
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else path
        problem = " ".join(str(syntax.problem or syntax.context or "syntax error").split())
        raise error(f"{where}: not valid YAML: {problem}") from None
    except (yaml.YAMLError, RecursionError) as other:
        raise error(f"{path}: not valid YAML: {' '.join(str(other).split())}") from None


def read_json(path: str, error: type[BanetError] = ConfigError):
    """`parse_json` of the file at `path`."""
    return parse_json(read_text(path, error), path, error)


def csv_rows(path: str, error: type[BanetError] = ConfigError) -> list[tuple[int, list[str]]]:
    """`(line number, cells)` of each row of a CSV file with any non-blank cell.

    Raises:
        `error`: naming the file and line, when it is not UTF-8 or the `csv`
            module cannot split a row (a NUL byte, an unclosed quote at the end).
    """
    lines = read_text(path, error).splitlines(keepends=True)
    reader = csv.reader(lines, strict=True)
    rows = []
    try:
        for row in reader:
            if any(cell.strip() for cell in row):
                rows.append((reader.line_num, row))
    except csv.Error as syntax:
        raise error(f"{path}:{reader.line_num}: not a readable CSV row: {syntax}") from None
    return rows
