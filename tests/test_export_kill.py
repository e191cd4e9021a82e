"""An export killed outright (SIGKILL) leaves only whole files under their final names, and the next one finishes
with the same bytes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPORT = os.path.join(ROOT, "deploy", "export_tflite.py")
KILL_WORKER = os.path.join(ROOT, "tests", "kill_worker.py")
# Where the export is killed, in the order it reaches them: inside the SavedModel, a .tflite, the parity report.
KILL_POINTS = ("saved_model", "banet_float32.tflite", "parity.json")


MODEL_FILES = ("saved_model", "banet_float32.tflite")


def _digests(path) -> dict[str, str]:
    """The SHA-256 of a file, or of each file of a folder, by its path inside."""
    import hashlib

    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {str(p.relative_to(path.parent)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def _whole(out) -> set[str]:
    """The names of the export folder's files, each checked to be complete; temporaries are left aside."""
    from banet_tf.runtime import metadata

    names = set()
    for entry in out.iterdir():
        if entry.name.startswith("."):
            continue
        names.add(entry.name)
        if entry.suffix == ".tflite":
            description, holds = metadata.verified(entry.read_bytes(), str(entry))  # raises unless whole
            assert holds and description["format"] == entry.stem.removeprefix("banet_"), entry
        elif entry.suffix == ".json":
            json.loads(entry.read_text())
        elif entry.suffix == ".md":
            assert entry.read_text().endswith("\n"), entry
        elif entry.name == "saved_model":
            assert (entry / "saved_model.pb").is_file() and (entry / "variables" / "variables.index").is_file()
    return names


@pytest.mark.slow
def test_a_killed_export_leaves_whole_files_and_the_next_export_finishes(kitti_root, tmp_path):
    from banet_tf.models.estimator import build_banet

    model = tmp_path / "model.keras"
    build_banet("vanilla", "mobilenet_v2", (64, 160)).save(str(model))
    out = tmp_path / "export"
    args = ["--model", str(model), "--dataset", "kitti", "--data-root", str(kitti_root[0]), "--out", str(out),
            "--formats", "float32", "--parity-samples", "2", "--gpu-placement", "off", "--head-forms", "fixed"]
    env = {**os.environ, "PYTHONPATH": ROOT}
    seen, written = set(), {}  # each model file that a killed export left whole: its bytes' digests
    for point in KILL_POINTS:
        killed = subprocess.run([sys.executable, KILL_WORKER, point, "--", *args], capture_output=True, text=True,
                                timeout=600, cwd=ROOT, env=env)
        assert killed.returncode == -9, (point, killed.returncode, killed.stdout[-2000:], killed.stderr[-2000:])
        assert "kill_worker: killed" in killed.stdout, killed.stdout[-2000:]
        # What was being written is a temporary beside its final name, which is absent or the last whole one.
        assert any(entry.name.startswith(".") for entry in out.iterdir()), sorted(os.listdir(out))
        names = _whole(out)
        assert point not in names or point in seen, (point, names)
        seen |= names
        written.update({name: _digests(out / name) for name in names if name in MODEL_FILES})
    finished = subprocess.run([sys.executable, EXPORT, *args], capture_output=True, text=True, timeout=600, cwd=ROOT,
                              env=env)
    assert finished.returncode == 0, finished.stdout[-3000:] + finished.stderr[-3000:]
    assert "temporary file(s) that a killed export left" in finished.stdout
    assert sorted(os.listdir(out)) == ["banet_float32.tflite", "export.json", "parity.json", "parity.md",
                                       "saved_model"]
    assert _whole(out) == set(os.listdir(out))
    # Every export of one model writes the same bytes (with --head-forms fixed, as for a deterministic run):
    # the SavedModel and the .tflite that the killed exports finished are the final export's, to the bit.
    assert set(written) == set(MODEL_FILES)
    for name, digests in written.items():
        assert _digests(out / name) == digests, name
