"""The depth-estimation task: images in [0, 255] to depth in metres.

The task owns what turns the head's logits into a prediction: the sigmoid of
Eq. 3 and the scaling by `max_depth_m`. The backbone and head stay free of
both, so a change of dataset range never touches them.
"""

from __future__ import annotations

import keras

from banet_tf.config import ModelConfig
from banet_tf.layers import ImagePreprocessing
from banet_tf.models.backbones import BACKBONE_NAME, build_backbone
from banet_tf.models.head import INTERMEDIATE_NAMES, banet_head
from banet_tf.models.registry import BACKBONE_SPECS

INPUT_NAME = "images"
OUTPUT_NAME = "depth"
# Layers whose ops stay float in an int8 model (post-training and QAT alike): Eq. 2's softmax,
# Eq. 3's sum_i A_i * f_i (from int8 logits and features), the sigmoid and the scaling to metres.
# In int8 the depth would have 256 levels. `head.INT8_FLOAT_CANDIDATES` lists what may stay float too.
INT8_FLOAT_LAYERS = ("attention", "depth_logits", "depth_normalized", OUTPUT_NAME)


def build_banet(
    variant: str = "full",
    backbone: str = "densenet161",
    input_size: tuple[int, int] = (192, 608),
    max_depth: float = 80.0,
    backbone_weights: str | None = None,
    outputs: str = "depth",
) -> keras.Model:
    """Builds a BANet depth estimator.

    Args:
        variant: `"full"`, `"vanilla"`, `"forward"`, `"backward"`, `"markov"`
            or `"local"` (paper Section III-A).
        backbone: `"densenet161"` (the paper's), `"densenet121"`,
            `"densenet169"`, `"densenet201"`, `"resnet50"` or `"mobilenet_v2"`.
        input_size: `(height, width)`, both multiples of 32. The paper uses
            (192, 608) on KITTI and (384, 512) on DIODE.
        max_depth: Depth in metres of a sigmoid output of 1 (80 on KITTI).
        backbone_weights: None (random), `"imagenet"` or a backbone
            `.weights.h5` path.
        outputs: `"depth"` for the deployable model, or `"all"` for a model
            whose outputs are a dict of `"depth"`, `"stages"` and every
            intermediate map of `expose_intermediates`.

    Returns:
        A `keras.Model` taking float32 RGB in [0, 255], (B, H, W, 3), and
        returning depth in metres, (B, H, W, 1) (or the dict above).

    Raises:
        ValueError: a bad variant, backbone, input size or max depth, naming
            the value and the valid choices.
    """
    config = ModelConfig(
        variant=variant,
        backbone=backbone,
        input_size=input_size,
        max_depth_m=max_depth,
        backbone_weights=backbone_weights,
    )
    if outputs not in ("depth", "all"):
        raise ValueError(f"outputs must be 'depth' or 'all'. Received: outputs={outputs!r}")
    model = build_banet_from_config(config)
    return expose_intermediates(model) if outputs == "all" else model


def build_banet_from_config(config: ModelConfig) -> keras.Model:
    """Builds the depth estimator that a `ModelConfig` describes."""
    images = keras.Input((*config.input_size, 3), name=INPUT_NAME)
    x = ImagePreprocessing(BACKBONE_SPECS[config.backbone].preprocessing, name="preprocessing")(images)
    stages = build_backbone(config.backbone, config.input_size, config.backbone_weights)(x)
    head = banet_head(stages, config.variant)
    # The output stays float32 under a mixed-precision policy: float16 steps are 3 cm at 60 m.
    depth = keras.layers.Activation("sigmoid", name="depth_normalized", dtype="float32")(head["depth_logits"])
    depth = keras.layers.Rescaling(config.max_depth_m, name=OUTPUT_NAME, dtype="float32")(depth)
    return keras.Model(images, depth, name=f"banet_{config.variant}_{config.backbone}")


def build_banet_head(variant: str, stage_shapes) -> keras.Model:
    """The head alone, with the five stages as inputs (for tests and analysis).

    Args:
        variant: One of the six variants.
        stage_shapes: Five `(h, w, channels)` tuples at strides 2-32.

    Returns:
        A `keras.Model` from `[s1..s5]` to the dict of `banet_head`.
    """
    stages = [keras.Input(shape, name=f"s{i}") for i, shape in enumerate(stage_shapes, start=1)]
    return keras.Model(stages, banet_head(stages, variant), name=f"banet_{variant}_head")


def expose_intermediates(model: keras.Model) -> keras.Model:
    """A model that shares `model`'s weights and returns its intermediate maps.

    Works on any model from `build_banet`, also one loaded from `.keras`.

    Returns:
        A `keras.Model` whose output is a dict: `"depth"` (metres),
        `"stages"` (the five backbone stages), and those of
        `banet_tf.models.head.INTERMEDIATE_NAMES` that the variant has
        (`"attention"` is A, the per-pixel stage weights that sum to 1).
    """
    backbone = model.get_layer(BACKBONE_NAME)
    # The backbone is called once, so its only inbound node is the model's.
    stages = list(backbone._inbound_nodes[0].output_tensors)
    outputs = {"depth": model.get_layer(OUTPUT_NAME).output, "stages": stages}
    names = {layer.name for layer in model.layers}
    for name in INTERMEDIATE_NAMES:
        if name in names:
            outputs[name] = model.get_layer(name).output
    return keras.Model(model.input, outputs, name=f"{model.name}_intermediates")


def load_model(path: str) -> keras.Model:
    """Loads a `.keras` BANet model in Keras' safe mode (no code in the file runs)."""
    return keras.saving.load_model(path, safe_mode=True)
