"""The layer names by which the rest of the project finds the model's layers: the contract between
`banet_tf.models` and `banet_tf.deploy` (the head's forms, the output BNs' folding, the int8 float-layer
selection, QAT's input range and float layers, the integer-only file's layer groups), written once.

`banet_tf.models.estimator` and `banet_tf.models.head` name their layers from here; a D2S module's layers are
`d2s_<role>_<stage>_<part>` (`<role>`: forward, backward or feature; `<stage>`: 1-5) and
`d2s_<role>_<part>` for what serves the role's five maps at once.
"""

from __future__ import annotations

import re

INPUT = "images"
PREPROCESSING = "preprocessing"  # the backbone's input normalisation (`ImagePreprocessing`)
ATTENTION_INPUTS = "attention_inputs"  # the D2S maps that Eq. 2's fusion convolution takes
FUSION_LOGITS = "attention_logits"  # Eq. 2's convolution
ATTENTION = "attention"  # Eq. 2's softmax: the stage weights A
DEPTH_LOGITS = "depth_logits"  # Eq. 3's sum
DEPTH_NORMALIZED = "depth_normalized"  # the sigmoid
OUTPUT = "depth"  # the scaling to metres
D2S_PREFIX = "d2s_"
OUTPUT_BN_SUFFIX = "_out_bn"  # a D2S module's output BN (`banet_tf.deploy.fold` folds it)
# A D2S module's 1x1 convolution of one stage; group 1 is the stage.
STAGE_CONVOLUTION = re.compile(r"d2s_[a-z]+_(\d+)_conv")


def d2s_module(role: str) -> str:
    """The name prefix of a D2S module's layers: `d2s_forward`, `d2s_backward`, `d2s_feature`."""
    return f"{D2S_PREFIX}{role}"


# The float tail of every int8 model: in int8 the depth would have 256 levels.
INT8_FLOAT_LAYERS = (ATTENTION, DEPTH_LOGITS, DEPTH_NORMALIZED, OUTPUT)
# What an int8 export may keep float beyond the float tail, in the order `banet_tf.deploy.int8.select_float`
# tries them: (name, regular expression on layer names). First the D2S modules' map stacks after each stage's
# 1x1 conv and depth-to-space (one int8 scale for five stages' maps), then each feature module's stage 1x1
# conv, the coarsest first.
INT8_FLOAT_CANDIDATES = (
    ("D2S map stacks", r"d2s_[a-z]+_\d_d2s|d2s_[a-z]+_(?:local|context|add|out_bn|maps)\w*|features"),
    *((f"feature 1x1 conv, stage {i}", f"d2s_feature_{i}_conv") for i in (5, 4, 3, 2, 1)),
)
# What the integer-only file keeps int16 whatever the selection finds (`banet_tf.deploy.integer`).
INT16_LAYERS = (PREPROCESSING, FUSION_LOGITS, ATTENTION, DEPTH_NORMALIZED, OUTPUT)


def layer_group(layer: str) -> str:
    """A layer's group for the integer-only selection: its D2S module (`d2s_forward_3_conv` -> `d2s_forward`),
    the attention's inputs, or the layer itself."""
    if layer.startswith(D2S_PREFIX):
        return "_".join(layer.split("_")[:2])
    return ATTENTION_INPUTS if layer.startswith(ATTENTION_INPUTS) else layer
