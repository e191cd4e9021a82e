"""benchmarks/op_profile.py: every operator of a model cut out and timed alone."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    import keras
    import tensorflow as tf

    inputs = keras.Input((16, 24, 3), batch_size=1)
    x = keras.layers.Conv2D(8, 3, padding="same", activation="relu")(inputs)
    y = keras.layers.DepthwiseConv2D(3, padding="same")(x)
    outputs = keras.layers.Add()([x, keras.layers.Conv2D(8, 1)(y)])
    model = keras.Model(inputs, outputs)
    path = tmp_path_factory.mktemp("op_profile") / "small.tflite"
    path.write_bytes(tf.lite.TFLiteConverter.from_keras_model(model).convert())
    return str(path)


def test_every_operator_is_timed_alone_with_its_own_output(small_model):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import op_profile
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    from banet_tf.runtime.litert import op_details

    # Without the default delegate, so that the operators are listed as they are in the file.
    interpreter = Interpreter(model_path=small_model,
                              experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    interpreter.allocate_tensors()
    ops = op_details(interpreter)
    tensors = {t["index"]: t for t in interpreter.get_tensor_details()}
    result = op_profile.profile(small_model, threads=1, runs=3)
    assert [r["op"] for r in result["rows"]] == [op["op_name"] for op in ops]
    assert [r["op"] for r in result["rows"]] == ["CONV_2D", "DEPTHWISE_CONV_2D", "CONV_2D", "ADD"]
    for row, op in zip(result["rows"], ops, strict=True):
        assert row["ms"] > 0
        assert row["output_shape"] == list(tensors[op["outputs"][0]]["shape"])
        assert row["output"] == tensors[op["outputs"][0]]["name"]
    assert result["sum_ms"] == pytest.approx(sum(r["ms"] for r in result["rows"]), abs=0.01)
    assert sum(result["by_op"].values()) == pytest.approx(result["sum_ms"], abs=0.05)
    assert result["model_ms"] > 0


def test_the_cli_writes_json_and_needs_no_tensorflow(small_model, tmp_path):
    out = tmp_path / "ops.json"
    script = os.path.join(ROOT, "benchmarks", "op_profile.py")
    code = (f"import runpy, sys; sys.argv = ['op_profile.py', {small_model!r}, '--runs', '2', '--threads', '1', "
            f"'--out', {str(out)!r}]\n"
            f"try:\n    runpy.run_path({script!r}, run_name='__main__')\n"
            "except SystemExit as e:\n    assert not e.code, e.code\n"
            "assert 'tensorflow' not in sys.modules, 'op_profile imported tensorflow'\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    result = json.loads(out.read_text())
    assert len(result["rows"]) == 4 and "CONV_2D" in result["by_op"]
    assert "operators:" in run.stdout


def test_a_missing_or_unreadable_model_is_named(tmp_path):
    script = os.path.join(ROOT, "benchmarks", "op_profile.py")
    missing = subprocess.run([sys.executable, script, str(tmp_path / "none.tflite")], capture_output=True, text=True)
    assert missing.returncode == 2 and "none.tflite" in missing.stderr
    junk = tmp_path / "junk.tflite"
    junk.write_bytes(np.arange(64, dtype=np.uint8).tobytes())
    bad = subprocess.run([sys.executable, script, str(junk)], capture_output=True, text=True)
    assert bad.returncode == 2 and "junk.tflite is not a readable .tflite model" in bad.stderr, bad.stderr
