"""The few layers BANet needs that Keras does not ship.

Everything else in the model is a stock Keras layer, so that a saved model
loads in Keras' safe mode and converts to builtin TFLite ops. Importing this
module registers the layers (`banet_tf.models.estimator` registers them and
the model class; `banet_tf.load_model` does it for you).

`core` holds the preprocessing, depth-to-space, the maps' additions, BNs, context and softmax, and Eq. 3's
fusion; `attention` holds Eq. 1's directional attention and the convolutions on blocks of pixels.
"""

from banet_tf.layers.attention import (
    ATTENTION_DIRECTIONS,
    FUSION_BLOCK,
    BlockConvolution,
    DirectionalAttention,
    MapwiseConvolution,
    MapwiseInputs,
    attention_inputs,
)
from banet_tf.layers.core import (
    PACKAGE,
    PREPROCESSING_MODES,
    AttentionFusion,
    ContextPooling,
    ContextUpsampling,
    DepthToSpace,
    ImagePreprocessing,
    MapAddition,
    MapBatchNormalization,
    MapSoftmax,
    OutputBatchNormFold,
    StageBatchNormalization,
    active_fold,
    preprocess_images,
)

__all__ = [
    "ATTENTION_DIRECTIONS",
    "AttentionFusion",
    "BlockConvolution",
    "ContextPooling",
    "ContextUpsampling",
    "DepthToSpace",
    "DirectionalAttention",
    "FUSION_BLOCK",
    "ImagePreprocessing",
    "MapAddition",
    "MapBatchNormalization",
    "MapSoftmax",
    "MapwiseConvolution",
    "MapwiseInputs",
    "OutputBatchNormFold",
    "PACKAGE",
    "PREPROCESSING_MODES",
    "StageBatchNormalization",
    "active_fold",
    "attention_inputs",
    "preprocess_images",
]
