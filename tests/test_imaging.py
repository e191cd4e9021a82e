import os

import cv2
import numpy as np
import pytest

from banet_tf import fileio
from banet_tf.runtime import imaging


def test_fit_and_restore_geometry():
    image = np.zeros((375, 1242, 3), np.uint8)
    image[:, :621] = 200
    network_input, placement = imaging.fit_to_input(image, (192, 608))
    assert network_input.shape == (192, 608, 3) and network_input.dtype == np.float32
    assert placement.valid_size == (184, 608)
    assert np.all(network_input[184:] == 0)
    depth = np.where(np.arange(608) < 304, 10.0, 20.0)[None, :].repeat(192, 0)
    depth[184:] = 99.0  # the padding rows: none of them may reach the image
    restored = imaging.restore_to_image(depth, placement)
    assert restored.shape == (375, 1242)
    assert restored[:, :600].max() == pytest.approx(10.0) and restored[:, 650:].min() == pytest.approx(20.0)
    assert restored.max() == pytest.approx(20.0)
    # A tall image pads on the right: its padding columns are cropped too, and each row keeps its depth.
    tall = np.zeros((600, 200, 3), np.uint8)
    network_input, placement = imaging.fit_to_input(tall, (192, 608))
    assert placement.valid_size == (192, 64) and np.all(network_input[:, 64:] == 0)
    depth = np.full((192, 608), 99.0)
    depth[:, :64] = np.linspace(1.0, 5.0, 192)[:, None]
    restored = imaging.restore_to_image(depth, placement)
    assert restored.shape == (600, 200) and restored.max() <= 5.0 + 1e-5
    np.testing.assert_allclose(restored[:, 100], cv2.resize(depth[:, :64].astype(np.float32), (200, 600),
                                                            interpolation=cv2.INTER_LINEAR)[:, 100], rtol=1e-6)
    assert restored[0, 0] < 1.1 and restored[-1, -1] > 4.9


def test_png16_encoding_round_trip(tmp_path):
    depth = np.array([[0.0, 1.0], [12.345, 255.99]], np.float32)
    paths = imaging.write_depth_outputs(str(tmp_path), "x", depth, max_depth_m=80)
    png = cv2.imread(paths["png16"], cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    np.testing.assert_allclose(png / 256.0, depth, atol=0.5 / 256)
    np.testing.assert_array_equal(np.load(paths["npy"], allow_pickle=False), depth)
    color = cv2.imread(paths["color"])
    assert color.shape[0] == 2 and color.shape[1] > 2
    with pytest.raises(ValueError, match="does not fit a uint16 PNG"):
        imaging.depth_to_png16(np.array([300.0]))


def test_colorize_legend_and_invalid_pixels():
    depth = np.linspace(1, 40, 200 * 300, dtype=np.float32).reshape(200, 300)
    depth[0, 0] = 0
    color = imaging.colorize_depth(depth, max_depth_m=40)
    assert color.shape[0] == 200 and color.shape[1] > 300 and color.dtype == np.uint8
    assert np.all(color[0, 0] == 0)
    # Near is bright, far is dark.
    assert color[199, 299].sum() < color[1, 1].sum()
    # The legend is white with dark text: it holds both.
    legend = color[:, 300:]
    assert legend.max() == 255 and (legend.sum(-1) < 100).any()


def test_read_rgb_names_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.png"):
        imaging.read_rgb(str(tmp_path / "missing.png"))
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ValueError, match="broken.png: not a readable image: not a PNG file"):
        imaging.read_rgb(str(broken))


def test_images_are_checked_from_their_headers_before_decoding(tmp_path, monkeypatch):
    import cv2
    from conftest import png_claiming

    from banet_tf.data.image_header import image_header

    huge = tmp_path / "huge.png"
    huge.write_bytes(png_claiming(60000, 60000))
    with pytest.raises(ValueError, match=r"huge.png: 60000 x 60000 pixels \(3600.0 MP\) is over the 100 MP limit"):
        imaging.read_rgb(str(huge))
    empty = tmp_path / "empty.png"
    empty.write_bytes(png_claiming(0, 10))
    with pytest.raises(ValueError, match="empty.png: its header says 0 x 10 pixels; an image cannot be empty"):
        imaging.read_rgb(str(empty))
    rgb = np.random.default_rng(0).integers(0, 255, (30, 40, 3), dtype=np.uint8)
    photo = tmp_path / "photo.jpg"
    cv2.imwrite(str(photo), rgb)
    assert image_header(str(photo)).pixels == 1200
    monkeypatch.setenv("BANET_MAX_IMAGE_PIXELS", "1000")
    with pytest.raises(ValueError, match=r"photo.jpg: 40 x 30 pixels \(0.0 MP\) is over the 0.001 MP limit"):
        imaging.read_rgb(str(photo))
    monkeypatch.delenv("BANET_MAX_IMAGE_PIXELS")
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(photo.read_bytes()[:-100])
    with pytest.raises(ValueError, match="cut.jpg: not a readable image: truncated JPEG"):
        imaging.read_rgb(str(cut))
    tiff = tmp_path / "scan.tiff"
    cv2.imwrite(str(tiff), rgb)
    with pytest.raises(ValueError, match=r"scan.tiff: not an image this project reads \(PNG, JPEG, BMP, WebP\)"):
        imaging.read_rgb(str(tiff))
    # Grey, RGBA and 16-bit images are converted to 8-bit RGB, as OpenCV converts them.
    for name, image, channels in (("grey.png", rgb[..., 0], 1), ("rgba.png", np.dstack([rgb, rgb[..., :1]]), 4),
                                  ("deep.png", rgb.astype(np.uint16) * 257, 3)):
        cv2.imwrite(str(tmp_path / name), image)
        assert image_header(str(tmp_path / name)).channels == channels
        assert imaging.read_rgb(str(tmp_path / name)).shape == (30, 40, 3)
    np.testing.assert_array_equal(imaging.read_rgb(str(tmp_path / "deep.png")), rgb[..., ::-1])  # written as BGR


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    path = str(tmp_path / "summary.json")
    fileio.write_json(path, {"a": 1})

    class Unserializable:
        pass

    with pytest.raises(TypeError):
        fileio.write_json(path, {"a": Unserializable()})
    assert open(path).read().strip() == '{\n  "a": 1\n}'
    assert os.listdir(tmp_path) == ["summary.json"]
