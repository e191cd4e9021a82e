import pytest

from banet_tf import build_banet
from banet_tf.config import ModelConfig, nearest_valid_size, parse_input_size


def test_unknown_variant_names_value_and_lists_valid_ones():
    with pytest.raises(ValueError) as info:
        build_banet(variant="bidirectional", backbone="mobilenet_v2", input_size=(64, 64))
    message = str(info.value)
    assert "'bidirectional'" in message
    for variant in ("full", "vanilla", "forward", "backward", "markov", "local"):
        assert variant in message


def test_unknown_backbone_names_value_and_lists_valid_ones():
    with pytest.raises(ValueError) as info:
        build_banet(backbone="vgg16", input_size=(64, 64))
    message = str(info.value)
    assert "'vgg16'" in message
    for backbone in ("densenet161", "densenet121", "densenet169", "densenet201", "resnet50", "mobilenet_v2"):
        assert backbone in message


@pytest.mark.parametrize(
    "size, nearest, bad",
    [
        ((190, 600), "(192, 608)", "height 190 and width 600"),
        ((352, 1216), None, None),
        ((375, 1242), "(384, 1248)", "height 375 and width 1242"),
        ((192, 610), "(192, 608)", "width 610 is"),
        ((10, 64), "(32, 64)", "height 10 is"),
    ],
)
def test_input_size_must_be_multiple_of_32_with_nearest_suggested(size, nearest, bad):
    if nearest is None:
        assert ModelConfig(input_size=size).input_size == size
        return
    with pytest.raises(ValueError) as info:
        build_banet(backbone="mobilenet_v2", input_size=size)
    message = str(info.value)
    assert f"Received: input_size={size}" in message
    assert f"Nearest valid size: {nearest}" in message
    assert bad in message


@pytest.mark.parametrize("max_depth", [0, -1.0, float("nan"), float("inf")])
def test_max_depth_must_be_positive(max_depth):
    with pytest.raises(ValueError, match=r"max_depth must be a finite number > 0.*Received: max_depth="):
        build_banet(backbone="mobilenet_v2", input_size=(64, 64), max_depth=max_depth)


def test_bad_outputs_option():
    with pytest.raises(ValueError, match="outputs must be 'depth' or 'all'. Received: outputs='maps'"):
        build_banet(backbone="mobilenet_v2", input_size=(64, 64), outputs="maps")


def test_input_size_parsing():
    assert parse_input_size("192x608") == (192, 608)
    assert parse_input_size([384, 512]) == (384, 512)
    with pytest.raises(ValueError, match="'192by608'"):
        parse_input_size("192by608")
    with pytest.raises(ValueError, match="two integers"):
        parse_input_size((192.0, 608))
    assert nearest_valid_size(15) == 32 and nearest_valid_size(47) == 32 and nearest_valid_size(49) == 64


def test_config_dict_round_trip_and_unknown_fields():
    config = ModelConfig(variant="local", backbone="resnet50", input_size=(384, 512), max_depth_m=50)
    assert ModelConfig.from_dict(config.to_dict()) == config
    assert config.max_depth_m == 50.0 and isinstance(config.max_depth_m, float)
    with pytest.raises(ValueError, match=r"Unknown model config field\(s\) \['depth'\]"):
        ModelConfig.from_dict({"depth": 80})
