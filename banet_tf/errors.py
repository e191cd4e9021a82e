"""The project's own errors, and how an entry script reports them.

A `BanetError` is a problem with what the user gave (a dataset, config,
model or file), with a message that names it. An entry script runs its main
through `run`, which prints such an error as one line on stderr and exits 2;
anything else is a bug and keeps its traceback. Standard library only: the
LiteRT runtime uses it on a device without TensorFlow.
"""

from __future__ import annotations

import sys

EXIT_BAD_INPUT = 2


class BanetError(Exception):
    """A dataset, config, model or file that the project cannot use, named in the message."""


class ConfigError(BanetError, ValueError):
    """A configuration value out of its range, or settings that do not fit together."""


class MissingFileError(BanetError, FileNotFoundError):
    """A file or folder that the user named, or that a step needs, does not exist."""


class InputError(BanetError, ValueError):
    """An input image, video or folder that is missing, of an unknown kind, or cannot be decoded."""


class ModelFileError(BanetError, ValueError):
    """A model file (`.keras` or `.tflite`) that is missing, unreadable, or not a BANet depth model."""


def run(main, argv=None) -> int:
    """`main(argv)`'s exit status; a `BanetError` becomes `error: <message>` on stderr and status 2."""
    try:
        return main(argv)
    except BanetError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
