"""The BANet head: D2S modules, bidirectional attention and fusion.

Built from stock Keras layers plus `DepthToSpace` and `AttentionFusion`, each
named after the paper's symbol so that every intermediate map can be read
back from a model (see `banet_tf.models.estimator.expose_intermediates`):

=====================  ===========================================  ==========
layer name             paper symbol                                  shape
=====================  ===========================================  ==========
`d2s_feature_{i}`      f_i = D^F_i(s_i)                              H x W x 1
`d2s_forward_{i}`      s^f_i = D^f_i(s_i)                            H x W x 1
`d2s_backward_{i}`     s^b_i = D^b_i(s_i)                            H x W x 1
`d2s_forward_maps`     s^f_1 (+) ... (+) s^f_N                        H x W x N
`forward_attention`    G^f = a^f_1 (+) ... (+) a^f_N, each a^f_i a     H x W x N
                       9x9 conv over s^f_1..s^f_i (one layer,
                       `DirectionalAttention`)
`backward_attention`   G^b = a^b_1 (+) ... (+) a^b_N, a^b_i over       H x W x N
                       s^b_i..s^b_N
`attention_logits`     G(G^f (+) G^b), 3x3 conv                       H x W x N
`attention`            A = softmax over the N channels                H x W x N
`features`             F = f_1 (+) ... (+) f_N                        H x W x N
`depth_logits`         D_u = sum_i A_i * f_i                          H x W x 1
=====================  ===========================================  ==========

(+) is channel concatenation and i runs over the N = 5 stages.

Reference: Aich et al., "Bidirectional Attention Network for Monocular Depth
Estimation", Section III-A, Eq. 1-3 and Fig. 2.
"""

from __future__ import annotations

import keras

from banet_tf.config import VARIANTS
from banet_tf.layers import AttentionFusion, DepthToSpace, DirectionalAttention

STAGE_STRIDES = (2, 4, 8, 16, 32)

# The global context pools 32x32 windows of the full-resolution map.
GLOBAL_CONTEXT_POOL = 32
ATTENTION_KERNEL = 9
FUSION_KERNEL = 3
LOCAL_CONTEXT_KERNEL = 9

# Names of the head's intermediate maps, in the order listed above.
INTERMEDIATE_NAMES = (
    "features",
    "forward_attention",
    "backward_attention",
    "attention_logits",
    "attention",
    "depth_logits",
)


def _directions(variant):
    return {
        "full": ("forward", "backward"),
        "forward": ("forward",),
        "backward": ("backward",),
        "markov": ("forward", "backward"),
        "local": ("forward", "backward"),
        "vanilla": (),
    }[variant]


def global_context(local_map, name):
    """The global-context branch of a D2S module: pool, FC, upsample.

    Average-pools 32x32 windows of the single-channel map, mixes all
    `n = H/32 * W/32` cells with one fully connected layer (n -> n, ReLU),
    and upsamples bilinearly back to H x W. Its parameter count therefore
    depends on the input size, as the paper's tables show.

    Args:
        local_map: (B, H, W, 1) tensor, H and W multiples of 32.
        name: Prefix of the layer names.

    Returns:
        (B, H, W, 1) context map, to be added to `local_map`.
    """
    height, width = local_map.shape[1] // GLOBAL_CONTEXT_POOL, local_map.shape[2] // GLOBAL_CONTEXT_POOL
    cells = height * width
    x = keras.layers.AveragePooling2D(GLOBAL_CONTEXT_POOL, name=f"{name}_pool")(local_map)
    x = keras.layers.Flatten(name=f"{name}_flatten")(x)
    x = keras.layers.Dense(cells, activation="relu", name=f"{name}_fc")(x)
    x = keras.layers.Reshape((height, width, 1), name=f"{name}_reshape")(x)
    return keras.layers.UpSampling2D(
        GLOBAL_CONTEXT_POOL, interpolation="bilinear", name=f"{name}_upsample"
    )(x)


def d2s_module(stage, stride, name, context="global", output_activation=True):
    """The D2S module D(s) of the paper's Fig. 2 (grey box).

    BN + ReLU, a 1x1 conv to `stride^2` channels, depth-to-space to one
    full-resolution channel, plus a context map, then BN + ReLU.

    Args:
        stage: Backbone stage `s_i`, (B, H/stride, W/stride, C).
        stride: The stage's stride; also the D2S block size.
        name: Layer-name prefix; the module's output layer is named `name`.
        context: `"global"` (pool + FC + upsample) or `"local"` (one 9x9 conv,
            BANet-Local).
        output_activation: False for the feature modules D^F, which leave out
            the last BN + ReLU (green in Fig. 2) so that f_i can be negative.

    Returns:
        (B, H, W, 1) tensor.
    """
    x = keras.layers.BatchNormalization(name=f"{name}_bn")(stage)
    x = keras.layers.ReLU(name=f"{name}_relu")(x)
    x = keras.layers.Conv2D(stride * stride, 1, use_bias=False, name=f"{name}_conv")(x)
    local_map = DepthToSpace(stride, name=f"{name}_d2s")(x)
    if context == "global":
        context_map = global_context(local_map, name=f"{name}_context")
    elif context == "local":
        context_map = keras.layers.Conv2D(
            1, LOCAL_CONTEXT_KERNEL, padding="same", name=f"{name}_context_conv"
        )(local_map)
    else:
        raise ValueError(f"Unknown context {context!r}. Valid contexts: global, local.")
    if not output_activation:
        return keras.layers.Add(name=name)([local_map, context_map])
    x = keras.layers.Add(name=f"{name}_add")([local_map, context_map])
    x = keras.layers.BatchNormalization(name=f"{name}_out_bn")(x)
    return keras.layers.ReLU(name=name)(x)


def _concat(tensors, name):
    if len(tensors) == 1:
        return tensors[0]
    return keras.layers.Concatenate(axis=-1, name=name)(tensors)


def attention_maps(maps, direction, markov=False):
    """The forward or backward attention maps a_1..a_N of Eq. 1, stacked.

    Args:
        maps: `[s_1, ..., s_N]`, the D2S outputs of one direction.
        direction: `"forward"` (a_i sees s_1..s_i) or `"backward"` (s_i..s_N).
        markov: BANet-Markov: a_i sees only s_{i-1}, s_i (forward) or
            s_i, s_{i+1} (backward).

    Returns:
        (B, H, W, N): a_1..a_N, the paper's G^f (or G^b), from one
        `DirectionalAttention` layer named `{direction}_attention`.
    """
    stacked = _concat(maps, name=f"d2s_{direction}_maps")
    return DirectionalAttention(direction, markov=markov, kernel_size=ATTENTION_KERNEL,
                                name=f"{direction}_attention")(stacked)


def banet_head(stages, variant="full"):
    """Applies the BANet head of `variant` to the five backbone stages.

    Args:
        stages: `[s_1, ..., s_5]` at strides 2, 4, 8, 16, 32 of an input whose
            sides are multiples of 32.
        variant: One of `VARIANTS`.

    Returns:
        Dict of named tensors: always `"depth_logits"` (D_u, before the
        sigmoid); for the attention variants also `"features"`,
        `"attention_logits"`, `"attention"` and `"forward_attention"` and/or
        `"backward_attention"`.

    Reference: Eq. 1-3, Section III-A (variants).
    """
    if variant not in VARIANTS:
        raise ValueError(f"Unknown variant {variant!r}. Valid variants: {', '.join(VARIANTS)}.")
    height, width = stages[0].shape[1] * 2, stages[0].shape[2] * 2
    if len(stages) != len(STAGE_STRIDES) or any(
        (s.shape[1] * stride, s.shape[2] * stride) != (height, width) for s, stride in zip(stages, STAGE_STRIDES)
    ):
        raise ValueError(
            f"banet_head needs five stages at strides {STAGE_STRIDES} of an input whose sides are "
            f"multiples of 32. Received stage shapes: {[tuple(s.shape[1:]) for s in stages]}"
        )
    strides = list(STAGE_STRIDES)

    if variant == "vanilla":
        s5 = stages[-1]
        x = keras.layers.Conv2D(strides[-1] ** 2, 1, name="vanilla_conv")(s5)
        return {"depth_logits": DepthToSpace(strides[-1], name="depth_logits")(x)}

    context = "local" if variant == "local" else "global"
    markov = variant == "markov"
    outputs = {}
    attention_parts = []
    for direction in _directions(variant):
        maps = [
            d2s_module(s, stride, name=f"d2s_{direction}_{i}", context=context)
            for i, (s, stride) in enumerate(zip(stages, strides), start=1)
        ]
        outputs[f"{direction}_attention"] = attention_maps(maps, direction, markov=markov)
        attention_parts.append(outputs[f"{direction}_attention"])

    features = [
        d2s_module(s, stride, name=f"d2s_feature_{i}", context=context, output_activation=False)
        for i, (s, stride) in enumerate(zip(stages, strides), start=1)
    ]
    outputs["features"] = _concat(features, name="features")
    x = _concat(attention_parts, name="attention_inputs")
    outputs["attention_logits"] = keras.layers.Conv2D(
        len(stages), FUSION_KERNEL, padding="same", name="attention_logits"
    )(x)
    outputs["attention"] = keras.layers.Softmax(axis=-1, name="attention")(outputs["attention_logits"])
    outputs["depth_logits"] = AttentionFusion(name="depth_logits")(
        [outputs["attention"], outputs["features"]]
    )
    return outputs
