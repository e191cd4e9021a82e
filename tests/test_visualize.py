"""`python -m banet_tf.visualize`: the written maps are the model's own tensors."""

import os

import cv2
import keras
import numpy as np
import pytest

from banet_tf import build_banet
from banet_tf.runtime import imaging
from banet_tf.visualize import main

INPUT = (64, 96)


@pytest.fixture(scope="module")
def saved_models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("visualize")
    paths = {}
    for variant in ("full", "forward", "vanilla"):
        keras.utils.set_random_seed(1)
        paths[variant] = str(folder / f"{variant}.keras")
        build_banet(variant, backbone="mobilenet_v2", input_size=INPUT).save(paths[variant])
    return paths


@pytest.fixture
def photo(tmp_path):
    # 50x100: resized to 48x96 inside the 64x96 input, 16 rows of padding.
    rng = np.random.default_rng(0)
    path = str(tmp_path / "photo.png")
    cv2.imwrite(path, rng.integers(0, 256, (50, 100, 3), dtype=np.uint8))
    return path


def test_full_writes_every_map_and_they_are_the_models_tensors(saved_models, photo, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([saved_models["full"], photo, "--out", str(out)]) == 0
    assert "15 attention maps" in capsys.readouterr().out
    names = {"input", "depth", "figure"} | {f"attention_A{i}" for i in range(1, 6)} | {
        f"{d}_attention_a{i}" for d in ("forward", "backward") for i in range(1, 6)}
    assert {p[:-4] for p in os.listdir(out) if p.endswith(".png")} == names

    maps = np.load(out / "maps.npz")
    attention = maps["attention"]
    assert attention.shape == (*INPUT, 5)
    # For every pixel the five stage weights sum to 1, and none is negative.
    np.testing.assert_allclose(attention.sum(-1), 1.0, atol=1e-5)
    assert attention.min() >= 0
    assert tuple(maps["valid_size"]) == (48, 96)

    # The same tensors, read straight off the model's layers.
    model = keras.saving.load_model(saved_models["full"])
    network_input, _ = imaging.fit_to_input(imaging.read_rgb(photo), INPUT)
    probe = keras.Model(model.input, [model.get_layer(n).output for n in
                                      ("attention", "forward_attention", "backward_attention", "depth")])
    want = [np.asarray(t)[0] for t in probe(network_input[None])]
    np.testing.assert_allclose(attention, want[0], atol=1e-6)
    np.testing.assert_allclose(maps["forward_attention"], want[1], atol=1e-5)
    np.testing.assert_allclose(maps["backward_attention"], want[2], atol=1e-5)
    np.testing.assert_allclose(maps["depth"], want[3][..., 0], rtol=1e-5)

    # Each PNG shows its map: A_3 is the colour-mapped third channel (padding cut off), legend on the right.
    a3 = cv2.imread(str(out / "attention_A3.png"))
    np.testing.assert_array_equal(a3, imaging.colorize_map(attention[:48, :, 2], 0.0, 1.0))
    depth_png = cv2.imread(str(out / "depth.png"))
    assert depth_png.shape[0] == 48 and depth_png.shape[1] > 96
    figure = cv2.imread(str(out / "figure.png"))
    # Four rows (input and depth, A, a^f, a^b) of five 360-pixel panels, each under a 24-pixel title.
    def panel_height(name):
        h, w = cv2.imread(str(out / f"{name}.png")).shape[:2]
        return 24 + round(h * 360 / w)

    rows = [max(panel_height("input"), panel_height("depth")), panel_height("attention_A1"),
            panel_height("forward_attention_a1"), panel_height("backward_attention_a1")]
    assert figure.shape == (sum(rows), 5 * 360, 3)


def test_variants_write_only_the_maps_they_have(saved_models, photo, tmp_path, capsys):
    assert main([saved_models["forward"], photo, "--out", str(tmp_path / "f")]) == 0
    written = os.listdir(tmp_path / "f")
    assert "forward_attention_a5.png" in written and "attention_A1.png" in written
    assert not [p for p in written if p.startswith("backward")]
    assert "has no backward_attention" in capsys.readouterr().out

    assert main([saved_models["vanilla"], "middlebury", "--out", str(tmp_path / "v")]) == 0
    assert sorted(os.listdir(tmp_path / "v")) == ["depth.png", "figure.png", "input.png", "maps.npz"]
    assert set(np.load(tmp_path / "v" / "maps.npz")) == {"depth", "valid_size"}


def test_bad_inputs_are_named(saved_models, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing.keras"), "middlebury", "--out", str(tmp_path)])
    assert "model file not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([saved_models["full"], str(tmp_path / "nope.png"), "--out", str(tmp_path)])
    assert "nope.png" in capsys.readouterr().err
    broken = tmp_path / "broken.keras"
    broken.write_bytes(b"not a zip")
    with pytest.raises(SystemExit):
        main([str(broken), "middlebury", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert "could not load" in err and "broken.keras" in err
