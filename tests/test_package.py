"""The package as a user installs it: a wheel, in a virtual environment outside the repository, whose commands
run from any folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from banet_tf import quiet
from banet_tf.commands import COMMANDS

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh virtual environment with the project's wheel and, through a path file, this environment's
    dependencies (not its editable install of the project: a path file's own path files are not read)."""
    wheels = tmp_path_factory.mktemp("wheels")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "--disable-pip-version-check",
                    "-w", str(wheels), str(ROOT)], check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = wheels.glob("banet_tf-*.whl")
    venv = tmp_path_factory.mktemp("venv")
    base = getattr(sys, "_base_executable", sys.executable)
    subprocess.run([base, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()"
                                "['purelib'])"], check=True, capture_output=True, text=True).stdout.strip())
    (site / "dev-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--no-deps",
                    "--no-index", "--quiet", "--disable-pip-version-check", str(wheel)],
                   check=True, capture_output=True, text=True, timeout=300)
    env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = os.pathsep.join([str(venv / "bin"), env.get("PATH", "")])
    return venv, env, tmp_path_factory.mktemp("elsewhere")


def _run(installed, *command, timeout=120):
    venv, env, cwd = installed
    return subprocess.run([*command], capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)


def test_the_wheel_installs_the_package_and_its_page_outside_the_repository(installed):
    venv = installed[0]
    result = _run(installed, str(venv / "bin" / "python"), "-c",
                  "import banet_tf, banet_tf.runtime.web_server as w; print(banet_tf.__file__); print(w.WEB_ROOT)")
    assert result.returncode == 0, result.stderr
    package, web_root = result.stdout.split()
    assert Path(package).is_relative_to(venv) and not Path(package).is_relative_to(ROOT)
    for name in ("index.html", "app.js", "style.css", "package.json", "package-lock.json", "tools/cdp.mjs"):
        assert (Path(web_root) / name).is_file(), name


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_installed_command_explains_its_flags(installed, command):
    result = _run(installed, command, "--help")
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.startswith(f"usage: {command}"), result.stdout[:300]
    assert "Traceback" not in result.stderr


def test_the_installed_page_server_names_what_to_install_in_the_package(installed, tmp_path):
    (tmp_path / "banet_float32.tflite").write_bytes(b"")
    result = _run(installed, "banet-serve-web", str(tmp_path), "--port", "0", "--lifetime", "1")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.startswith("error: ") and "run `npm ci` in" in result.stderr
    assert str(installed[0]) in result.stderr  # the page folder inside the installed package


@pytest.mark.slow
def test_the_installed_pipeline_trains_exports_and_infers_from_another_folder(installed):
    # The embedded sample where the pipeline looks for it (data/sample_kitti under the current folder), written
    # small beforehand as `training/fit.py` writes it (its marker last): the 200-sample one takes a minute.
    from banet_tf import fileio
    from banet_tf.data.sample import write_kitti_sample

    sample = installed[2] / "data" / "sample_kitti"
    fileio.write_json(str(sample / ".complete"), write_kitti_sample(str(sample), count=24, seed=5))
    result = _run(installed, "banet-pipeline", "--epochs", "1", "--steps-per-epoch", "2", "--max-val-samples", "4",
                  "--formats", "float32", "--parity-samples", "4", "--gpu-placement", "off", timeout=900)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    cwd = installed[2]
    run = cwd / "runs" / "kitti_full_mobilenet_v2"
    assert json.loads((run / "export" / "parity.json").read_text())["rows"].keys() >= {"keras", "float32"}
    assert (run / "depth" / "middlebury_motorcycle_depth.npy").is_file()
    assert "$ banet-fit --out runs --epochs 1 --steps-per-epoch 2 --max-val-samples 4" in result.stdout
    assert "--parity-samples 4 --gpu-placement off" in result.stdout
    assert "writing the KITTI-layout sample" not in result.stdout  # the one written above was taken
    # As quiet as under ./dev: TensorFlow's and LiteRT's native notices are kept back.
    assert not [line for line in (result.stdout + result.stderr).splitlines()
                if quiet.NOTICES.search(line) or "tf_tfl_flatbuffer_helpers" in line], result.stderr[-2000:]
