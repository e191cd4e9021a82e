"""DenseNet161 as torchvision defines it, which `keras.applications` lacks.

Layer names follow torchvision's `densenet161().features` state-dict keys with
dots turned into underscores (`denseblock1.denselayer1.norm1` becomes
`denseblock1_denselayer1_norm1`), so that torchvision's ImageNet weights map
onto it one to one. Padding is explicit and symmetric, as in PyTorch.

Reference: Huang et al., "Densely Connected Convolutional Networks", CVPR 2017;
the BANet paper uses DenseNet161 as its backbone (Section IV).
"""

from __future__ import annotations

import keras

# torchvision's BatchNorm2d default; keras.applications' DenseNets use 1.001e-5.
TORCH_BN_EPSILON = 1e-5
# PyTorch momentum 0.1 on the new value is Keras momentum 0.9 on the old one.
TORCH_BN_MOMENTUM = 0.9

DENSENET161 = {"growth_rate": 48, "stem_features": 96, "block_layers": (6, 12, 36, 24), "bottleneck": 4}


def _bn(name):
    return keras.layers.BatchNormalization(
        epsilon=TORCH_BN_EPSILON, momentum=TORCH_BN_MOMENTUM, name=name
    )


def _dense_layer(x, growth_rate, bottleneck, prefix):
    y = _bn(f"{prefix}_norm1")(x)
    y = keras.layers.ReLU(name=f"{prefix}_relu1")(y)
    y = keras.layers.Conv2D(bottleneck * growth_rate, 1, use_bias=False, name=f"{prefix}_conv1")(y)
    y = _bn(f"{prefix}_norm2")(y)
    y = keras.layers.ReLU(name=f"{prefix}_relu2")(y)
    y = keras.layers.ZeroPadding2D(1, name=f"{prefix}_pad2")(y)
    y = keras.layers.Conv2D(growth_rate, 3, use_bias=False, name=f"{prefix}_conv2")(y)
    return keras.layers.Concatenate(name=f"{prefix}_concat")([x, y])


def densenet_stages(
    images,
    growth_rate=48,
    stem_features=96,
    block_layers=(6, 12, 36, 24),
    bottleneck=4,
):
    """Applies a torchvision-style DenseNet and returns its five stages.

    Args:
        images: Normalised image tensor (B, H, W, 3).
        growth_rate: Channels each dense layer adds (48 for DenseNet161).
        stem_features: Channels of the 7x7 stem convolution (96).
        block_layers: Dense layers per block (6, 12, 36, 24).
        bottleneck: Width multiplier of the 1x1 bottleneck (4).

    Returns:
        `[s1, ..., s5]` at strides 2, 4, 8, 16, 32: the stem after BN+ReLU,
        the outputs of dense blocks 1-3, and block 4 after the final BN+ReLU.
    """
    x = keras.layers.ZeroPadding2D(3, name="pad0")(images)
    x = keras.layers.Conv2D(stem_features, 7, strides=2, use_bias=False, name="conv0")(x)
    x = _bn("norm0")(x)
    s1 = keras.layers.ReLU(name="relu0")(x)
    x = keras.layers.ZeroPadding2D(1, name="pad_pool0")(s1)
    # Zero padding equals PyTorch's -inf padding here: the input is post-ReLU.
    x = keras.layers.MaxPooling2D(3, strides=2, name="pool0")(x)

    stages = [s1]
    for block_index, num_layers in enumerate(block_layers, start=1):
        for layer_index in range(1, num_layers + 1):
            x = _dense_layer(
                x, growth_rate, bottleneck, f"denseblock{block_index}_denselayer{layer_index}"
            )
        if block_index < len(block_layers):
            stages.append(x)
            prefix = f"transition{block_index}"
            x = _bn(f"{prefix}_norm")(x)
            x = keras.layers.ReLU(name=f"{prefix}_relu")(x)
            x = keras.layers.Conv2D(x.shape[-1] // 2, 1, use_bias=False, name=f"{prefix}_conv")(x)
            x = keras.layers.AveragePooling2D(2, strides=2, name=f"{prefix}_pool")(x)
    x = _bn("norm5")(x)
    stages.append(keras.layers.ReLU(name="relu5")(x))
    return stages
