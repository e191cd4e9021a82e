import os

import numpy as np
import pytest

from banet_tf import BACKBONES, BackboneWeightsError, build_backbone, build_banet
from banet_tf.models.backbones import stage_channels
from banet_tf.models.head import STAGE_STRIDES

INPUT = (64, 96)
EXPECTED_CHANNELS = {
    "densenet161": (96, 384, 768, 2112, 2208),
    "densenet121": (64, 256, 512, 1024, 1024),
    "densenet169": (64, 256, 512, 1280, 1664),
    "densenet201": (64, 256, 512, 1792, 1920),
    "resnet50": (64, 256, 512, 1024, 2048),
    "mobilenet_v2": (96, 144, 192, 576, 1280),
}


@pytest.mark.parametrize("name", BACKBONES)
def test_five_stages_at_strides_2_to_32(name):
    backbone = build_backbone(name, INPUT)
    assert backbone.name == "backbone"
    shapes = [tuple(s.shape[1:3]) for s in backbone.outputs]
    assert shapes == [(INPUT[0] // s, INPUT[1] // s) for s in STAGE_STRIDES]
    assert stage_channels(backbone) == EXPECTED_CHANNELS[name]


def test_densenet161_follows_torchvision_layout():
    backbone = build_backbone("densenet161", INPUT)
    names = {layer.name for layer in backbone.layers}
    for name in ("conv0", "norm0", "denseblock1_denselayer1_norm1", "denseblock1_denselayer1_conv2",
                 "transition3_conv", "denseblock4_denselayer24_conv2", "norm5"):
        assert name in names
    assert "denseblock4_denselayer25_conv1" not in names
    conv1 = backbone.get_layer("denseblock3_denselayer36_conv1")
    # Block 3 starts from transition 2: 768 / 2 = 384 channels.
    assert conv1.kernel.shape == (1, 1, 384 + 35 * 48, 4 * 48)
    assert backbone.get_layer("norm0").epsilon == 1e-5


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """No network and an empty Keras cache, whatever the machine has."""
    import urllib.error

    import keras.src.utils.file_utils as file_utils
    from keras.src.backend import config

    def refuse(url, *args, **kwargs):
        raise urllib.error.URLError("network is unreachable")

    monkeypatch.setattr(file_utils, "urlretrieve", refuse)
    monkeypatch.setattr(config, "keras_home", lambda: str(tmp_path / "keras_home"))
    return tmp_path


@pytest.mark.parametrize("name", ["mobilenet_v2", "resnet50", "densenet121"])
def test_imagenet_weights_offline_fail_naming_the_url(offline, name):
    with pytest.raises(BackboneWeightsError) as info:
        build_banet("full", backbone=name, input_size=(64, 64), backbone_weights="imagenet")
    message = str(info.value)
    assert f"ImageNet weights of backbone '{name}'" in message
    assert "https://storage.googleapis.com/" in message and ".h5" in message
    assert "offline" in message


def test_densenet161_imagenet_weights_point_to_the_converter():
    with pytest.raises(BackboneWeightsError, match="python -m banet_tf.weights.convert_torchvision"):
        build_banet(backbone="densenet161", input_size=(64, 64), backbone_weights="imagenet")


def test_backbone_weights_file_round_trip(tmp_path, rng):
    source = build_backbone("mobilenet_v2", INPUT)
    for variable in source.trainable_weights:
        variable.assign(rng.normal(scale=0.05, size=variable.shape).astype("float32"))
    path = str(tmp_path / "mobilenet_v2.weights.h5")
    source.save_weights(path)
    model = build_banet("vanilla", backbone="mobilenet_v2", input_size=INPUT, backbone_weights=path)
    loaded = model.get_layer("backbone")
    images = rng.normal(size=(1, *INPUT, 3)).astype("float32")
    for a, b in zip(source(images), loaded(images), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_backbone_weights_file_errors_name_the_file(tmp_path):
    missing = str(tmp_path / "nope.weights.h5")
    with pytest.raises(BackboneWeightsError, match="Backbone weights file not found: .*nope.weights.h5"):
        build_backbone("mobilenet_v2", INPUT, missing)
    wrong_suffix = tmp_path / "weights.pth"
    wrong_suffix.write_bytes(b"\0")
    with pytest.raises(BackboneWeightsError, match=r"weights.pth' must end in '.weights.h5'"):
        build_backbone("mobilenet_v2", INPUT, str(wrong_suffix))
    other = str(tmp_path / "resnet.weights.h5")
    build_backbone("resnet50", INPUT).save_weights(other)
    with pytest.raises(BackboneWeightsError,
                       match=r"Could not load backbone weights from .*resnet.weights.h5.* 'mobilenet_v2'"):
        build_backbone("mobilenet_v2", INPUT, other)
    assert os.path.exists(other)
