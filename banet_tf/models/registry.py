"""What BANet is built from, by name: the six variants and the pluggable backbones.

Plain data without Keras, so that the configuration and the command lines
list the names from here (`config.VARIANTS`, `config.BACKBONES`) without
loading a framework, and `head` and `backbones` build from the same tables.
"""

from __future__ import annotations

import dataclasses

# The attention directions of each variant (paper Section III-A); vanilla has none.
VARIANT_DIRECTIONS: dict[str, tuple[str, ...]] = {
    "full": ("forward", "backward"),
    "vanilla": (),
    "forward": ("forward",),
    "backward": ("backward",),
    "markov": ("forward", "backward"),
    "local": ("forward", "backward"),
}


@dataclasses.dataclass(frozen=True)
class BackboneSpec:
    """How to build one backbone and where its five stages are.

    Args:
        preprocessing: `ImagePreprocessing` mode its ImageNet weights expect.
        application: Name of its `keras.applications` constructor, or None
            when it is built here (DenseNet161, in torchvision's layout).
        stage_layers: Names of the layers whose outputs are `s1..s5`.
    """

    preprocessing: str
    application: str | None = None
    stage_layers: tuple[str, ...] = ()


def _keras_densenet_stages(blocks):
    b1, b2, b3, _ = blocks
    return ("conv1_relu", f"conv2_block{b1}_concat", f"conv3_block{b2}_concat", f"conv4_block{b3}_concat", "relu")


BACKBONE_SPECS: dict[str, BackboneSpec] = {
    "densenet161": BackboneSpec(preprocessing="torch"),
    "densenet121": BackboneSpec("torch", "DenseNet121", _keras_densenet_stages((6, 12, 24, 16))),
    "densenet169": BackboneSpec("torch", "DenseNet169", _keras_densenet_stages((6, 12, 32, 32))),
    "densenet201": BackboneSpec("torch", "DenseNet201", _keras_densenet_stages((6, 12, 48, 32))),
    "resnet50": BackboneSpec(
        "caffe", "ResNet50",
        ("conv1_relu", "conv2_block3_out", "conv3_block4_out", "conv4_block6_out", "conv5_block3_out"),
    ),
    # s5 is the final 1x1 expansion (1280 channels), the network's last feature map.
    "mobilenet_v2": BackboneSpec(
        "tf", "MobileNetV2",
        ("block_1_expand_relu", "block_3_expand_relu", "block_6_expand_relu", "block_13_expand_relu", "out_relu"),
    ),
}
