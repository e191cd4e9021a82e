"""The description a `.tflite` carries (banet_tf.runtime.metadata) and `python -m banet_tf.runtime.describe`."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def tiny_tflite():
    """A small float32 image model `.tflite` (a 3x3 convolution to one map) without metadata."""
    from conftest import tiny_tflite

    return tiny_tflite()


def _outputs(content: bytes, x: np.ndarray) -> np.ndarray:
    from banet_tf.runtime.litert import interpreter_of

    interpreter = interpreter_of(model_content=content)
    interpreter.allocate_tensors()
    interpreter.set_tensor(interpreter.get_input_details()[0]["index"], x)
    interpreter.invoke()
    return interpreter.get_tensor(interpreter.get_output_details()[0]["index"])


def test_metadata_round_trip_keeps_the_graph(tiny_tflite):
    from banet_tf.runtime import metadata

    assert metadata.read(tiny_tflite) is None
    description = {"variant": "full", "backbone": "mobilenet_v2", "input": {"size": [8, 8]},
                   "training": {"focal_px": 360.77}}
    content = metadata.embed(tiny_tflite, description)
    read = metadata.read(content)
    assert {k: v for k, v in read.items() if k != metadata.DIGEST_KEY} == description
    assert metadata.verified(content) == (read, True)
    assert metadata.verified(tiny_tflite) == (None, False)
    x = np.random.default_rng(1).uniform(0, 1, (1, 8, 8, 3)).astype("float32")
    np.testing.assert_array_equal(_outputs(content, x), _outputs(tiny_tflite, x))
    # The converter's own metadata (min_runtime_version) is kept; a second embed replaces ours.
    from ai_edge_litert import schema_py_generated as schema

    def names(c):
        model = schema.Model.GetRootAs(c, 0)
        return sorted(model.Metadata(i).Name().decode() for i in range(model.MetadataLength()))

    again = metadata.embed(content, {"variant": "vanilla"})
    assert metadata.verified(again)[0]["variant"] == "vanilla" and again.count(b"content_sha256") == 1
    assert names(again) == sorted({*names(tiny_tflite), metadata.METADATA_NAME})


def test_every_changed_byte_of_an_exported_model_is_refused_by_its_digest(tiny_tflite):
    """Each byte of a described model, flipped in turn: the digest check refuses every one, before any parsing."""
    from banet_tf.errors import ModelFileError
    from banet_tf.runtime import metadata

    content = metadata.embed(tiny_tflite, {"variant": "full", "format": "float32"})
    assert metadata.verified(content, "m.tflite")[1]
    refused = 0
    for i in range(len(content)):
        for flip in (0x01, 0x80):
            changed = bytearray(content)
            changed[i] ^= flip
            with pytest.raises(ModelFileError, match=r"^m.tflite:? ") as error:
                metadata.verified(bytes(changed), "m.tflite")
            refused += "does not match the digest its export recorded" in str(error.value)
    # Every flip is refused. All say so as a digest mismatch but those that break the file identifier (4 bytes)
    # or the digest's own key (19): the key cannot be found, and the entry's JSON then no longer parses.
    assert refused >= 2 * (len(content) - 4 - len('"content_sha256": "'))
    # A digest removed from the description, with the file made to agree, is refused too, not taken as none.
    stripped = content.replace(b'"content_sha256": "', b'"content_sha25X": "')
    with pytest.raises(ModelFileError, match="records no content_sha256"):
        metadata.verified(stripped, "m.tflite")
    with pytest.raises(ModelFileError, match="does not match the digest"):
        metadata.verified(content[:-1], "m.tflite")


def test_the_runtime_and_describe_refuse_a_changed_model_with_one_line(tiny_tflite, tmp_path):
    import cv2

    from banet_tf.runtime import metadata

    content = bytearray(metadata.embed(tiny_tflite, {"format": "float32", "variant": "full"}))
    weights = bytes(content).find(np.random.default_rng(0).normal(size=(3, 3, 3, 1)).astype("float32")
                                  .transpose(3, 0, 1, 2).tobytes()[:8])
    assert weights > 0
    content[weights + 2] ^= 0x10  # one weight's low mantissa bits: a model that still loads, with another depth
    model = tmp_path / "changed.tflite"
    model.write_bytes(bytes(content))
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((16, 16, 3), 100, np.uint8))
    expected = (f"error: {model}: its content does not match the digest its export recorded "
                "(the file is damaged or was changed)\n")
    for command in ([sys.executable, "deploy/infer_tflite.py", str(model), str(image), "--out", str(tmp_path / "o")],
                    [sys.executable, "-m", "banet_tf.runtime.describe", str(model)]):
        result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
        assert (result.returncode, result.stderr, result.stdout) == (2, expected, "")
    assert not (tmp_path / "o").exists()


def test_metadata_refuses_what_is_not_a_model_or_not_its_json(tiny_tflite, tmp_path):
    from banet_tf.errors import ModelFileError
    from banet_tf.runtime import metadata

    with pytest.raises(ModelFileError, match="notes.txt is not a .tflite"):
        metadata.read(b"not a flatbuffer at all", "notes.txt")
    content = metadata.embed(tiny_tflite, {"variant": "full"})
    spoiled = content.replace(b'"variant": "full"}', b'"variant": "full"!')  # the same length: offsets hold
    assert spoiled != content
    with pytest.raises(ModelFileError, match="m.tflite: its banet_tf metadata is not JSON"):
        metadata.read(spoiled, "m.tflite")
    start = content.index(b'{"content_sha256"')
    end = content.index(b"}", start) + 1
    listed = content[:start] + b'["variant"' + b" " * (end - start - 11) + b"]" + content[end:]
    with pytest.raises(ModelFileError, match="not a JSON object"):
        metadata.read(listed, "m.tflite")
    with pytest.raises(ModelFileError, match="cut.tflite: not a readable .tflite flatbuffer"):
        metadata.read(content[:64], "cut.tflite")


def test_describe_prints_metadata_tensors_and_ops(tiny_tflite, tmp_path):
    from banet_tf.runtime import metadata

    bare = tmp_path / "bare.tflite"
    bare.write_bytes(tiny_tflite)
    described = tmp_path / "described.tflite"
    described.write_bytes(metadata.embed(tiny_tflite, {"variant": "forward", "backbone": "mobilenet_v2",
                                                        "format": "float32", "input": {"size": [8, 8]},
                                                        "output": {"units": "m", "max_depth": 80.0}}))
    command = [sys.executable, "-m", "banet_tf.runtime.describe"]
    text = subprocess.run([*command, str(described)], capture_output=True, text=True, check=True)
    # It runs on a device: TensorFlow is never imported.
    driver = ("import sys\nfrom banet_tf.runtime.describe import main\nmain(sys.argv[1:])\n"
              "print('TENSORFLOW', any(m.split('.')[0] == 'tensorflow' for m in sys.modules))")
    no_tf = subprocess.run([sys.executable, "-c", driver, str(described)], capture_output=True, text=True,
                           check=True, cwd=ROOT)
    assert "TENSORFLOW False" in no_tf.stdout
    assert "BANet-forward (mobilenet_v2), float32, 8x8 input, depth in m up to 80.0" in text.stdout
    assert "input serving_default_x:0: 1x8x8x3 float32" in text.stdout or "1x8x8x3 float32" in text.stdout
    assert "CONV_2D 1" in text.stdout
    assert "content digest: holds (SHA-256, as its export recorded it)" in text.stdout
    assert "warning" not in text.stderr
    as_json = subprocess.run([*command, "--json", str(bare)], capture_output=True, text=True, check=True)
    info = json.loads(as_json.stdout)
    assert info["metadata"] is None and info["ops"] == {"CONV_2D": 1} and info["digest"] == "none recorded"
    assert info["input"][0]["shape"] == [1, 8, 8, 3] and info["output"][0]["shape"] == [1, 8, 8, 1]
    assert "bare.tflite has no banet_tf metadata" in as_json.stderr
    missing = subprocess.run([*command, str(tmp_path / "none.tflite")], capture_output=True, text=True)
    assert missing.returncode == 2 and "none.tflite" in missing.stderr


def test_a_model_without_metadata_runs_with_a_warning_and_cannot_be_rescaled(tiny_tflite, tmp_path):
    import cv2

    model = tmp_path / "elsewhere.tflite"
    model.write_bytes(tiny_tflite)
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((16, 16, 3), 100, np.uint8))
    command = [sys.executable, "deploy/infer_tflite.py", str(model), str(image), "--out", str(tmp_path / "out")]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert "elsewhere.tflite: no banet_tf metadata" in result.stderr
    assert (tmp_path / "out" / "frame_depth.npy").is_file()
    result = subprocess.run([*command, "--focal-px", "500"], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2
    assert "elsewhere.tflite does not record the focal length of its training camera" in result.stderr


def test_intrinsics_file_rescales_like_focal_px_and_bad_files_exit_2(tiny_tflite, tmp_path):
    """`--intrinsics K.txt` reads fx from a KITTI-style camera matrix; a missing or malformed file is one error line."""
    import cv2

    from banet_tf.runtime.imaging import fit_to_input, focal_scale
    from banet_tf.runtime.metadata import embed

    model = tmp_path / "camera.tflite"
    model.write_bytes(embed(tiny_tflite, {"format": "float32", "training": {"focal_px": 50.0}}))
    rgb = np.random.default_rng(1).integers(0, 255, (16, 24, 3), dtype=np.uint8)
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    intrinsics = tmp_path / "K.txt"
    intrinsics.write_text("7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 7.215377e+02 1.728540e+02 "
                          "0.000000e+00 0.000000e+00 1.000000e+00\n")

    def infer(*flags, out):
        command = [sys.executable, "deploy/infer_tflite.py", str(model), str(image), "--out", str(tmp_path / out),
                   *flags]
        return subprocess.run(command, capture_output=True, text=True, cwd=ROOT)

    plain, by_file, by_flag = infer(out="plain"), infer("--intrinsics", str(intrinsics), out="file"), \
        infer("--focal-px", "721.5377", out="flag")
    for result in (plain, by_file, by_flag):
        assert result.returncode == 0, result.stderr
    assert "the training camera is assumed (focal 50.0 px at the model's input)" in plain.stdout
    assert "camera: fx 721.5 px; depth rescaled from the training camera's 50.0 px" in by_file.stdout
    depth = {name: np.load(tmp_path / name / "frame_depth.npy") for name in ("plain", "file", "flag")}
    np.testing.assert_array_equal(depth["file"], depth["flag"])
    factor = focal_scale(721.5377, fit_to_input(rgb, (8, 8))[1], 50.0)
    assert factor != pytest.approx(1.0, rel=0.1)
    np.testing.assert_allclose(depth["file"], depth["plain"] * factor, rtol=1e-6)

    missing = infer("--intrinsics", str(tmp_path / "none.txt"), out="missing")
    assert missing.returncode == 2 and f"--intrinsics: file not found: {tmp_path / 'none.txt'}" in missing.stderr
    for bad in ("721.5 0 609.5\n0 721.5\n", "fx 0 0 0 1 0 0 0 1\n", "-5 0 1 0 5 1 0 0 1\n"):
        intrinsics.write_text(bad)
        result = infer("--intrinsics", str(intrinsics), out="bad")
        assert result.returncode == 2, (bad, result.stderr)
        assert result.stderr.startswith(f"error: --intrinsics: {intrinsics}"), (bad, result.stderr)
        assert "Traceback" not in result.stderr
    assert not (tmp_path / "missing").exists() and not (tmp_path / "bad").exists()


def test_accelerator_runs_compiled_model_with_cpu_fallback(tiny_tflite, tmp_path):
    """`--accelerator`: LiteRT's CompiledModel; on a machine without the accelerator, the CPU, saying why.

    The depth is the interpreter's, bit for bit, wherever the CPU runs it.
    """
    import cv2

    from banet_tf.runtime.litert import DepthModel

    model = tmp_path / "m.tflite"
    model.write_bytes(tiny_tflite)
    x = np.random.default_rng(2).uniform(0, 255, (8, 8, 3))
    reference = DepthModel(str(model)).predict(x)
    for accelerator in ("cpu", "gpu", "npu"):
        with DepthModel(str(model), accelerator=accelerator) as compiled:
            depth = compiled.predict(x)
            assert compiled.benchmark(3)["runs"] == 3
            engine = compiled.engine
        if accelerator == "cpu" or engine.startswith("the CPU: no"):
            assert engine == "LiteRT's CompiledModel on the CPU (XNNPACK)" if accelerator == "cpu" else \
                engine.startswith(f"the CPU: no usable {accelerator.upper()} here (") or \
                engine.startswith(f"the CPU: no {accelerator.upper()} here ("), engine
            np.testing.assert_array_equal(depth, reference)
        else:  # a machine with that accelerator
            assert engine.startswith(f"LiteRT's CompiledModel on the {accelerator.upper()}"), engine
            np.testing.assert_allclose(depth, reference, rtol=1e-2, atol=1e-2)
    with pytest.raises(ValueError, match="Unknown accelerator 'tpu'"):
        DepthModel(str(model), accelerator="tpu")

    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((16, 16, 3), 90, np.uint8))
    command = [sys.executable, "deploy/infer_tflite.py", str(model), str(image), "--accelerator", "gpu"]
    result = subprocess.run([*command, "--out", str(tmp_path / "gpu")], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert "runs on the CPU: no usable GPU here (" in result.stdout or "runs on LiteRT's CompiledModel on the GPU" \
        in result.stdout, result.stdout
    assert "INFO: [" not in result.stdout + result.stderr  # LiteRT's own log stays back
    plain = subprocess.run([sys.executable, "deploy/infer_tflite.py", str(model), str(image), "--out",
                            str(tmp_path / "plain")], capture_output=True, text=True, cwd=ROOT)
    assert "runs on the LiteRT interpreter on the CPU (XNNPACK)" in plain.stdout
    if "no usable GPU" in result.stdout:
        np.testing.assert_array_equal(np.load(tmp_path / "gpu" / "frame_depth.npy"),
                                      np.load(tmp_path / "plain" / "frame_depth.npy"))
    bad = subprocess.run([*command[:-1], "tpu", "--out", str(tmp_path / "bad")], capture_output=True, text=True,
                         cwd=ROOT)
    assert bad.returncode == 2 and "invalid choice: 'tpu'" in bad.stderr


def test_a_video_is_the_colour_map_of_each_frames_depth_in_order_and_rescaled(tmp_path):
    """`run_video` on a model whose depth follows its input (1 m + brightness / 10): each frame of the mp4 is
    the colour map of that frame's depth, in order, on the fixed scale; `--focal-px` rescales every frame."""
    import cv2
    import tensorflow as tf

    from banet_tf.runtime.imaging import colorize_depth
    from banet_tf.runtime.infer import predict_image, run_video
    from banet_tf.runtime.litert import DepthModel
    from banet_tf.runtime.metadata import embed

    @tf.function(input_signature=[tf.TensorSpec((1, 16, 16, 3), tf.float32)])
    def brightness(x):
        return 1.0 + tf.reduce_mean(x, axis=-1, keepdims=True) / 10.0

    converter = tf.lite.TFLiteConverter.from_concrete_functions([brightness.get_concrete_function()], brightness)
    path = tmp_path / "bright.tflite"
    path.write_bytes(embed(converter.convert(), {"format": "float32", "training": {"focal_px": 10.0}}))
    model = DepthModel(str(path))
    ramp = np.linspace(0, 1, 32)[None, :, None]
    frames = [np.clip(ramp * level + offset, 0, 255).astype(np.uint8).repeat(32, 0).repeat(3, 2)
              for level, offset in ((60, 0), (0, 250), (250, 0), (0, 5))]
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5, (32, 32))
    for frame in frames:
        writer.write(frame)
    writer.release()

    def decoded(path):
        capture, pictures = cv2.VideoCapture(str(path)), []
        while (read := capture.read())[0]:
            pictures.append(read[1].astype(np.float32))
        return pictures

    sources = decoded(video)
    # fx 40 px on these 32-pixel-wide frames, fitted to the 16-pixel input, against the training camera's
    # 10 px there: depth x 40 * (16 / 32) / 10 = 2.
    for name, focal, factor in (("plain", None, 1.0), ("focal", 40.0, 2.0)):
        out = tmp_path / f"{name}.mp4"
        assert run_video(model, str(video), str(out), 40.0, log=lambda *a: None, focal_px=focal) == len(frames)
        pictures = decoded(out)
        assert len(pictures) == len(frames)
        expected = [colorize_depth(factor * predict_image(model, cv2.cvtColor(s.astype(np.uint8), cv2.COLOR_BGR2RGB)),
                                   40.0).astype(np.float32) for s in sources]
        for i, picture in enumerate(pictures):
            errors = [float(np.abs(picture - e).mean()) for e in expected]
            assert int(np.argmin(errors)) == i and errors[i] < 10.0, (name, i, errors)


def test_the_summary_says_when_the_depth_was_rescaled_to_match_float32():
    from banet_tf.runtime import metadata

    description = {"variant": "full", "backbone": "mobilenet_v2", "format": "int8", "input": {"size": [96, 320]},
                   "output": {"units": "m", "max_depth": 80.0, "depth_scale": 0.99460}, "version": "1"}
    assert "depth in m up to 80.0 (x0.9946 to match float32), banet-tf 1" in metadata.summary(description)
    del description["output"]["depth_scale"]
    assert "depth in m up to 80.0, banet-tf 1" in metadata.summary(description)
