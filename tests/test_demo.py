import json
import os

import cv2
import numpy as np
import pytest

from banet_tf import demo


def test_demo_on_middlebury_writes_depth_outputs(tmp_path, capsys):
    out = str(tmp_path / "demo")
    assert demo.main(["--backbone", "mobilenet_v2", "--input-size", "64x96", "--runs", "1", "--out", out]) == 0
    assert sorted(os.listdir(out)) == [
        "input.png", "prediction_depth.npy", "prediction_depth.png", "prediction_depth_color.png", "summary.json"
    ]
    depth = np.load(os.path.join(out, "prediction_depth.npy"), allow_pickle=False)
    assert depth.shape == (500, 741) and depth.dtype == np.float32
    # The input written is the photo itself, in RGB order on disk as BGR.
    from banet_tf.data.middlebury import load_motorcycle

    rgb, _ = load_motorcycle()
    np.testing.assert_array_equal(cv2.imread(os.path.join(out, "input.png"))[..., ::-1], rgb)
    png = cv2.imread(os.path.join(out, "prediction_depth.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    np.testing.assert_allclose(png / 256.0, depth, atol=0.5 / 256 + 1e-6)
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["config"]["backbone"] == "mobilenet_v2" and summary["input_size"] == [64, 96]
    assert summary["image_size"] == [500, 741]
    assert summary["parameters"]["trainable"] > 0 and summary["latency_ms"]["median"] > 0
    assert summary["depth_m"] == pytest.approx({"min": float(depth.min()), "median": float(np.median(depth)),
                                                "max": float(depth.max())})
    assert "random init" in capsys.readouterr().out


def test_demo_runs_a_saved_model_on_an_image(tmp_path):
    from banet_tf import build_banet

    model_path = str(tmp_path / "m.keras")
    model = build_banet("vanilla", backbone="mobilenet_v2", input_size=(64, 64), max_depth=10.0)
    rng = np.random.default_rng(1)
    for weight in model.weights:  # the output starts at zero: give it weights, so the depth varies
        if not np.any(weight.numpy()):
            weight.assign(rng.normal(0, 0.5, weight.shape).astype("float32"))
    model.save(model_path)
    image_path = str(tmp_path / "photo.jpg")
    photo = np.random.default_rng(0).integers(0, 256, (120, 90, 3), dtype=np.uint8)
    cv2.imwrite(image_path, photo)
    out = str(tmp_path / "out")
    assert demo.main(["--model", model_path, "--image", image_path, "--runs", "1", "--out", out]) == 0
    depth = np.load(os.path.join(out, "prediction_depth.npy"))
    assert json.load(open(os.path.join(out, "summary.json")))["input_size"] == [64, 64]
    # The saved model's own prediction, fitted and mapped back independently of the demo.
    from banet_tf.models.estimator import load_model

    rgb = photo[..., ::-1].astype(np.float32)  # written as BGR
    network_input = np.zeros((1, 64, 64, 3), np.float32)
    network_input[0, :, :48] = cv2.resize(rgb, (48, 64), interpolation=cv2.INTER_AREA)  # 90 * 64 / 120 = 48
    raw = np.asarray(load_model(model_path)(network_input, training=False))[0, :, :48, 0]
    expected = cv2.resize(raw, (90, 120), interpolation=cv2.INTER_LINEAR)
    assert depth.shape == (120, 90) and np.ptp(depth) > 1e-3  # a prediction that varies across the image
    np.testing.assert_allclose(depth, expected, rtol=1e-5, atol=1e-6)


def test_demo_errors(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="nothing.keras"):
        demo.main(["--model", str(tmp_path / "nothing.keras"), "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        demo.main(["--input-size", "100x100"])
    assert "Nearest valid size: (96, 96)" in capsys.readouterr().err
