"""The commands installed with the package (`[project.scripts]` in pyproject.toml), and how one starts another.

| command | module | the repository's script |
|---|---|---|
| `banet-fit` | `banet_tf.training.fit` | `training/fit.py` |
| `banet-evaluate` | `banet_tf.training.evaluate` | `training/evaluate.py` |
| `banet-export` | `banet_tf.deploy.export_cli` | `deploy/export_tflite.py` |
| `banet-infer` | `banet_tf.runtime.infer` | `deploy/infer_tflite.py` |
| `banet-pipeline` | `banet_tf.deploy.pipeline` | `deploy/pipeline.py` |
| `banet-describe` | `banet_tf.runtime.describe` | |
| `banet-serve-web` | `banet_tf.runtime.web_server` | `deploy/serve_web.py` |
| `banet-kitti-submission` | `banet_tf.runtime.kitti_submission` | `deploy/kitti_submission.py` |
| `banet-check-data` | `banet_tf.data.check` | |

Each entry imports its module only when it is called, so that `banet-infer` and `banet-describe` never import
TensorFlow (the runtime runs on a device that has only `ai_edge_litert`). Standard library only.
"""

from __future__ import annotations

import importlib
import os
import sys

from banet_tf.errors import run

COMMANDS = {
    "banet-fit": "banet_tf.training.fit",
    "banet-evaluate": "banet_tf.training.evaluate",
    "banet-export": "banet_tf.deploy.export_cli",
    "banet-infer": "banet_tf.runtime.infer",
    "banet-pipeline": "banet_tf.deploy.pipeline",
    "banet-describe": "banet_tf.runtime.describe",
    "banet-serve-web": "banet_tf.runtime.web_server",
    "banet-kitti-submission": "banet_tf.runtime.kitti_submission",
    "banet-check-data": "banet_tf.data.check",
}


def prog(default: str) -> str:
    """The name to show in `--help`: the installed command's (`banet-fit`) where it was called by it, else
    `default` (the repository's script, `python training/fit.py`)."""
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return name if name in COMMANDS else default


def module_command(module: str, *args: str) -> list[str]:
    """The argv that runs `python -m module args` with this interpreter."""
    return [sys.executable, "-m", module, *args]


def child_environment() -> dict[str, str]:
    """This process's environment, with the folder this `banet_tf` was imported from first on PYTHONPATH, so
    that a child process runs the same package whether it is installed, editable, or on `sys.path` only."""
    package_parent = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.pathsep.join(filter(None, [package_parent, os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path}


def _entry(command: str):
    def entry() -> int:
        return run(importlib.import_module(COMMANDS[command]).main)

    entry.__name__ = command.replace("-", "_")
    entry.__doc__ = f"`{command}`: `{COMMANDS[command]}.main` with the project's one-line errors."
    return entry


fit = _entry("banet-fit")
evaluate = _entry("banet-evaluate")
export = _entry("banet-export")
infer = _entry("banet-infer")
pipeline = _entry("banet-pipeline")
describe = _entry("banet-describe")
serve_web = _entry("banet-serve-web")
kitti_submission = _entry("banet-kitti-submission")
check_data = _entry("banet-check-data")
