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
    assert 0 < depth.min() and depth.max() < 80
    png = cv2.imread(os.path.join(out, "prediction_depth.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    np.testing.assert_allclose(png / 256.0, depth, atol=0.5 / 256 + 1e-6)
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["config"]["backbone"] == "mobilenet_v2" and summary["input_size"] == [64, 96]
    assert summary["image_size"] == [500, 741]
    assert summary["parameters"]["trainable"] > 0 and summary["latency_ms"]["median"] > 0
    assert "random init" in capsys.readouterr().out


def test_demo_runs_a_saved_model_on_an_image(tmp_path):
    from banet_tf import build_banet

    model_path = str(tmp_path / "m.keras")
    build_banet("vanilla", backbone="mobilenet_v2", input_size=(64, 64), max_depth=10.0).save(model_path)
    image_path = str(tmp_path / "photo.jpg")
    cv2.imwrite(image_path, np.full((120, 90, 3), 128, np.uint8))
    out = str(tmp_path / "out")
    demo.main(["--model", model_path, "--image", image_path, "--runs", "1", "--out", out])
    depth = np.load(os.path.join(out, "prediction_depth.npy"))
    assert depth.shape == (120, 90) and depth.max() <= 10.0
    assert json.load(open(os.path.join(out, "summary.json")))["input_size"] == [64, 64]


def test_demo_errors(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="nothing.keras"):
        demo.main(["--model", str(tmp_path / "nothing.keras"), "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        demo.main(["--input-size", "100x100"])
    assert "Nearest valid size: (96, 96)" in capsys.readouterr().err
