"""What the entry scripts print: no TensorFlow start-up notices by default, and bad input as one line, exit 2."""

import os
import subprocess
import sys

import pytest

from banet_tf import quiet

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _python(args, **env):
    environment = {key: value for key, value in os.environ.items() if key != quiet.VERBOSE_ENV}
    environment.update(PYTHONPATH=ROOT, **env)
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT, env=environment,
                          timeout=300)


def _notices(text):
    return [line for line in text.splitlines() if quiet.NOTICES.search(line)]


def test_native_output_keeps_every_line_but_the_known_notices(capfd):
    with quiet.native_output():
        os.write(2, b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\n")
        os.write(2, b"I0000 00:00:1797329918.967162   13694 port.cc:153] oneDNN custom operations are on.\n")
        os.write(2, b"E0000 00:00:1797326942.960591    5693 some_op.cc:12] a real native error\n")
        os.write(1, b"fully_quantize: 0, inference_type: 6, input_inference_type: FLOAT32, "
                    b"output_inference_type: FLOAT32\n")
        print("the project's own progress", flush=True)
    out, err = capfd.readouterr()
    assert out == "the project's own progress\n"
    assert err == "E0000 00:00:1797326942.960591    5693 some_op.cc:12] a real native error\n"


def test_native_output_writes_back_what_it_captured_when_the_call_fails(capfd):
    with pytest.raises(RuntimeError, match="conversion failed"), quiet.native_output():
        os.write(2, b"a native message explaining the failure\n")
        raise RuntimeError("conversion failed")
    assert capfd.readouterr().err == "a native message explaining the failure\n"


def test_importing_tensorflow_through_the_project_prints_no_start_up_notices():
    code = "import banet_tf, tensorflow as tf; print(int(tf.constant(2) * 2))"
    quiet_run = _python(["-c", code])
    assert quiet_run.returncode == 0 and quiet_run.stdout == "4\n", quiet_run.stderr
    assert not _notices(quiet_run.stderr), quiet_run.stderr
    # The notices are there to hide (TensorFlow 2.21 prints them at import), and BANET_VERBOSE shows them.
    verbose_run = _python(["-c", code], **{quiet.VERBOSE_ENV: "1"})
    assert verbose_run.returncode == 0 and _notices(verbose_run.stderr), verbose_run.stderr


@pytest.mark.parametrize("args, message", [
    (["training/fit.py", "--data-root", "/nonexistent"], "error: kitti: data root not found: /nonexistent"),
    (["training/fit.py", "--config", "/nonexistent.yaml"], "error: config file not found: /nonexistent.yaml"),
    (["deploy/infer_tflite.py", "/nonexistent.tflite", "README.md"], "error: README.md: not an image"),
    (["-m", "banet_tf.demo", "--model", "/nonexistent.keras"], "error: Model file not found: /nonexistent.keras"),
])
def test_bad_input_is_one_line_on_stderr_and_exit_2(args, message):
    result = _python(args)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(message), result.stderr[-2000:]


def test_the_export_passes_its_qat_flags_on_as_the_qat_command_takes_them():
    import argparse

    from banet_tf.deploy import export_cli, qat_options

    _, args = export_cli.parse_args(["--qat", "--qat-steps", "7", "--qat-batch-size", "3",
                                     "--qat-learning-rate", "1e-5", "--qat-target", "ground-truth",
                                     "--qat-ranges", "moving"])
    forwarded = qat_options.forwarded(args, prefix="qat-")
    assert forwarded == ["--steps", "7", "--batch-size", "3", "--learning-rate", "1e-05", "--target", "ground-truth",
                         "--ranges", "moving"]
    # `python -m banet_tf.deploy.qat` declares its flags with the same call (importing it switches to tf_keras).
    parser = argparse.ArgumentParser()
    qat_options.add_arguments(parser)
    qat = parser.parse_args(forwarded)
    assert (qat.steps, qat.batch_size, qat.learning_rate, qat.target, qat.ranges) == (7, 3, 1e-5, "ground-truth",
                                                                                     "moving")


def _one_error_line(result, message: str) -> None:
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(message), result.stderr[-2000:]


def test_hostile_files_get_one_line_naming_the_file_and_what_is_wrong(kitti_root, tmp_path):
    """The rows of the hostile-input table: a huge image header, a YAML syntax error, a damaged calibration."""
    import shutil

    from conftest import png_claiming, tiny_tflite

    from banet_tf.runtime import metadata

    model = tmp_path / "model.tflite"
    model.write_bytes(metadata.embed(tiny_tflite(), {"variant": "full", "format": "float32"}))
    huge = tmp_path / "huge.png"
    huge.write_bytes(png_claiming(60000, 60000))
    _one_error_line(_python(["deploy/infer_tflite.py", str(model), str(huge), "--out", str(tmp_path / "out")]),
                    f"error: {huge}: 60000 x 60000 pixels (3600.0 MP) is over the 100 MP limit")
    assert not (tmp_path / "out").exists()
    small = tmp_path / "small.png"
    small.write_bytes(png_claiming(40, 30))
    _one_error_line(_python(["deploy/infer_tflite.py", str(model), str(small), "--max-pixels", "1000", "--out",
                             str(tmp_path / "out")]), f"error: {small}: 40 x 30 pixels (0.0 MP) is over the 0.001 MP")
    config = tmp_path / "bad.yaml"
    config.write_text("data:\n  data_root: /data/kitti\nmodel: [unclosed\n")
    _one_error_line(_python(["training/fit.py", "--config", str(config)]), f"error: {config}:4:1: not valid YAML: ")
    as_json = tmp_path / "bad.json"
    as_json.write_text('{"data": {"data_root": "/data"},\n "model": {"variant": "full",}}\n')
    _one_error_line(_python(["training/fit.py", "--config", str(as_json)]),
                    f"error: {as_json}:2:30: not valid JSON: Expecting property name enclosed in double quotes")
    root = shutil.copytree(kitti_root[0], tmp_path / "kitti")
    calibration = sorted(root.glob("**/calib_cam_to_cam.txt"))[0]  # one date's
    calibration.write_text("".join(line + "\n" for line in calibration.read_text().splitlines()
                                   if not line.startswith("P_rect_02")))
    _one_error_line(_python(["-m", "banet_tf.data.check", "--dataset", "kitti", "--data-root", str(root)]),
                    f"error: kitti: {calibration}: no P_rect_02 line")
