"""The BANet head: D2S modules, bidirectional attention and fusion.

Built from stock Keras layers plus `DepthToSpace`, `DirectionalAttention`,
`MapwiseConvolution` (BANet-Local), `MapAddition`, `MapBatchNormalization`,
`MapSoftmax` and `AttentionFusion`, each named after the paper's symbol so that every
intermediate map can be read back from a model (see
`banet_tf.models.estimator.expose_intermediates`):

=====================  ===========================================  ==========
layer name             paper symbol                                  shape
=====================  ===========================================  ==========
`d2s_forward_maps`     s^f_1 (+) ... (+) s^f_N, s^f_i = D^f_i(s_i)    H x W x N
`d2s_backward_maps`    s^b_1 (+) ... (+) s^b_N                        H x W x N
`forward_attention`    G^f = a^f_1 (+) ... (+) a^f_N, each a^f_i a     H x W x N
                       9x9 conv over s^f_1..s^f_i (one layer,
                       `DirectionalAttention`)
`backward_attention`   G^b = a^b_1 (+) ... (+) a^b_N, a^b_i over       H x W x N
                       s^b_i..s^b_N
`attention_logits`     G(G^f (+) G^b), 3x3 conv                       H x W x N
`attention`            A = softmax over the N channels                H x W x N
`features`             F = f_1 (+) ... (+) f_N, f_i = D^F_i(s_i)      H x W x N
`depth_logits`         D_u = sum_i A_i * f_i                          H x W x 1
=====================  ===========================================  ==========

(+) is channel concatenation and i runs over the N = 5 stages. Each role's N
D2S modules are built packed (`d2s_maps`): per stage only the BN, ReLU, 1x1
conv and depth-to-space; the context, the addition and the last BN + ReLU run
once on the N maps together, each map with its own weights, on the maps laid
out as planes (one after another) wherever that saves a transpose under
LiteRT. A head of about seventy ops runs far faster under LiteRT than one of
15 separate full-resolution branches, and computes the same function.

Reference: Aich et al., "Bidirectional Attention Network for Monocular Depth
Estimation", Section III-A, Eq. 1-3 and Fig. 2.
"""

from __future__ import annotations

import contextlib
import contextvars

import keras

from banet_tf.config import VARIANTS
from banet_tf.layers import (
    AttentionFusion,
    BlockConvolution,
    ContextPooling,
    ContextUpsampling,
    DepthToSpace,
    DirectionalAttention,
    MapAddition,
    MapBatchNormalization,
    MapSoftmax,
    MapwiseConvolution,
    StageBatchNormalization,
)
from banet_tf.models import names
from banet_tf.models.registry import VARIANT_DIRECTIONS

STAGE_STRIDES = (2, 4, 8, 16, 32)

# While set (`stock_layers`), the head is built from the stock layers that computed its stage BNs, stage
# and fusion convolutions and global context before their LiteRT forms, in the same graph order: the
# layout of `.keras` files saved then, whose weights Keras stores by layer class and order.
_STOCK_LAYERS = contextvars.ContextVar("banet_stock_layers", default=False)


@contextlib.contextmanager
def stock_layers():
    """Builds heads from the stock layers of the same functions while active (see `_STOCK_LAYERS`)."""
    token = _STOCK_LAYERS.set(True)
    try:
        yield
    finally:
        _STOCK_LAYERS.reset(token)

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

INT8_FLOAT_CANDIDATES = names.INT8_FLOAT_CANDIDATES  # see `banet_tf.models.names`


def global_context(local_maps, name):
    """The global-context branch of the D2S modules, for N packed maps: pool, FC, upsample.

    Each map is average-pooled in 32x32 windows, its `n = H/32 * W/32` cells
    are mixed by its own fully connected layer (n -> n, ReLU), and the result
    is upsampled bilinearly back to H x W. The parameter count therefore
    depends on the input size, as the paper's tables show.

    The N maps share the ops: one pooling (`ContextPooling`, on the planes),
    one upsampling (`ContextUpsampling`, onto the planes), and the N FCs as
    one depthwise convolution whose kernel covers the whole pooled map, with
    `n` outputs per map (`kernel[y, x, i, m]` is FC i's weight from cell
    `(y, x)` to output cell `m`). That is the same function as N separate
    `Dense` layers with the same weights, in a handful of ops instead of N
    full-resolution branches.

    Args:
        local_maps: (B, H, W, N) tensor, H and W multiples of 32.
        name: Prefix of the layer names.

    Returns:
        (B, H, W, N) context maps, to be added to `local_maps`.
    """
    _, h, w, n = local_maps.shape
    pool = GLOBAL_CONTEXT_POOL
    height, width = h // pool, w // pool
    cells = height * width
    if _STOCK_LAYERS.get():
        x = _average_pool_in_two_steps(local_maps, pool, name=f"{name}_pool")
    else:
        x = ContextPooling(pool, name=f"{name}_pool")(local_maps)
    # (B, 1, 1, N * cells): channel i * cells + m is output cell m of map i.
    x = keras.layers.DepthwiseConv2D((height, width), depth_multiplier=cells, activation="relu",
                                     name=f"{name}_fc")(x)
    x = keras.layers.Reshape((n, height, width), name=f"{name}_reshape")(x)
    x = keras.layers.Permute((2, 3, 1), name=f"{name}_cells")(x)
    if _STOCK_LAYERS.get():
        return keras.layers.UpSampling2D(GLOBAL_CONTEXT_POOL, interpolation="bilinear", name=f"{name}_upsample")(x)
    return ContextUpsampling(GLOBAL_CONTEXT_POOL, name=f"{name}_upsample")(x)


def _average_pool_in_two_steps(maps, pool, name):
    """`ContextPooling`'s function in stock layers (`stock_layers`): planes, then pooled over rows and columns."""
    _, h, w, n = maps.shape
    height, width = h // pool, w // pool
    x = _planes(maps, name=f"{name}_planes")
    x = keras.layers.Reshape((n * h, width, pool), name=f"{name}_rows")(x)
    x = keras.layers.AveragePooling2D((pool, 1), name=f"{name}_row_mean")(x)
    x = keras.layers.Reshape((n * height * width, pool, 1), name=f"{name}_columns")(x)
    x = keras.layers.AveragePooling2D((1, pool), name=f"{name}_column_mean")(x)
    x = keras.layers.Reshape((n, height, width), name=f"{name}_cells")(x)
    return keras.layers.Permute((2, 3, 1), name=name)(x)


def d2s_maps(stages, strides, name, context="global", output_activation=True, output_name=None):
    """The D2S modules D(s_1) (+) ... (+) D(s_N) of one role, packed as (B, H, W, N).

    Per stage, the paper's D2S module (Fig. 2, grey box): BN + ReLU, a 1x1
    conv to `stride^2` channels and depth-to-space to one full-resolution
    map. The N maps are then concatenated (`concatenate_maps`), and the rest
    of every module runs on the packed maps at once, each map with its own
    weights: the context (`global_context`, or BANet-Local's 9x9 convs,
    `MapwiseConvolution`), the addition (`MapAddition`), and the last BN +
    ReLU (`MapBatchNormalization`: a BN over N channels is N single-channel
    BNs). The pooling, the addition and the BN run on the maps' planes, which
    the stacking makes and the attention takes.

    Args:
        stages: `[s_1, ..., s_N]`.
        strides: Their strides; also the D2S block sizes.
        name: Layer-name prefix; stage i's layers are `{name}_{i}_bn`,
            `_relu`, `_conv` and `_d2s`, the packed ones `{name}_local`,
            `{name}_context*`, `{name}_add`, `{name}_out_bn`, and the output
            is `output_name` (default `{name}_maps`).
        context: `"global"` (pool + FC + upsample) or `"local"` (one 9x9 conv
            per map, BANet-Local).
        output_activation: False for the feature modules D^F, which leave out
            the last BN + ReLU (green in Fig. 2) so that f_i can be negative.

    Returns:
        (B, H, W, N) tensor.
    """
    local = []
    for i, (stage, stride) in enumerate(zip(stages, strides, strict=True), start=1):
        stock = _STOCK_LAYERS.get()
        x = (keras.layers.BatchNormalization if stock else StageBatchNormalization)(name=f"{name}_{i}_bn")(stage)
        x = keras.layers.ReLU(name=f"{name}_{i}_relu")(x)
        if stock:
            x = keras.layers.Conv2D(stride * stride, 1, use_bias=False, name=f"{name}_{i}_conv")(x)
        else:  # plain unless the export finds blocks faster for the few outputs of the finest stages (deploy.forms)
            x = BlockConvolution(stride * stride, 1, block=(1, 1), padding="same", use_bias=False,
                                 name=f"{name}_{i}_conv")(x)
        local.append(DepthToSpace(stride, name=f"{name}_{i}_d2s")(x))
    local_maps = concatenate_maps(local, name=f"{name}_local")
    if context == "global":
        context_maps = global_context(local_maps, name=f"{name}_context")
    elif context == "local":
        context_maps = MapwiseConvolution(LOCAL_CONTEXT_KERNEL, name=f"{name}_context_conv")(local_maps)
    else:
        raise ValueError(f"Unknown context {context!r}. Valid contexts: global, local.")
    output_name = output_name or f"{name}_maps"
    if not output_activation:
        return MapAddition(name=output_name)([local_maps, context_maps])
    x = MapAddition(name=f"{name}_add")([local_maps, context_maps])
    x = MapBatchNormalization(name=f"{name}{names.OUTPUT_BN_SUFFIX}")(x)
    return keras.layers.ReLU(name=output_name)(x)


def _planes(maps, name):
    """(B, H, W, n) maps as (B, n, H*W) planes, in stock layers (the last named `name`).

    A transpose; none for one map.
    """
    _, h, w, n = maps.shape
    if n == 1:
        return keras.layers.Reshape((1, h * w), name=name)(maps)
    x = keras.layers.Reshape((h * w, n), name=f"{name}_pixels")(maps)
    return keras.layers.Permute((2, 1), name=name)(x)


def concatenate_maps(maps, name):
    """The channel concatenation of (B, H, W, n_i) map stacks, computed on planes.

    Each stack becomes n_i planes of H*W pixels (a transpose; none for a
    single map), the planes are concatenated one after another, and one
    transpose of (sum n_i, H*W) to (H*W, sum n_i) makes the channels.
    Under LiteRT a channel concatenation of few-channel int8 maps copies a
    few bytes at a time; this form copies whole planes. The
    converter cancels a stack's transpose to planes against a transpose
    from planes that produced it (`banet_tf.fast.planes.from_planes`). Stock
    layers only; the last is named `name`.
    """
    if len(maps) == 1:
        return maps[0]
    _, h, w, _ = maps[0].shape
    if any(tuple(m.shape[1:3]) != (h, w) for m in maps):
        raise ValueError(f"concatenate_maps needs maps of one size. Received: {[tuple(m.shape) for m in maps]}")
    planes = [_planes(m, name=f"{name}_planes_{i + 1}") for i, m in enumerate(maps)]
    x = keras.layers.Concatenate(axis=1, name=f"{name}_planes")(planes)
    x = keras.layers.Permute((2, 1), name=f"{name}_transpose")(x)
    return keras.layers.Reshape((h, w, x.shape[-1]), name=name)(x)


def attention_maps(maps, direction, markov=False):
    """The forward or backward attention maps a_1..a_N of Eq. 1, stacked.

    Args:
        maps: (B, H, W, N): `s_1 (+) ... (+) s_N`, the D2S outputs of one direction.
        direction: `"forward"` (a_i sees s_1..s_i) or `"backward"` (s_i..s_N).
        markov: BANet-Markov: a_i sees only s_{i-1}, s_i (forward) or
            s_i, s_{i+1} (backward).

    Returns:
        (B, H, W, N): a_1..a_N, the paper's G^f (or G^b), from one
        `DirectionalAttention` layer named `{direction}_attention`.
    """
    return DirectionalAttention(direction, markov=markov, kernel_size=ATTENTION_KERNEL,
                                name=f"{direction}_attention")(maps)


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
        (s.shape[1] * stride, s.shape[2] * stride) != (height, width)
        for s, stride in zip(stages, STAGE_STRIDES, strict=True)
    ):
        raise ValueError(
            f"banet_head needs five stages at strides {STAGE_STRIDES} of an input whose sides are "
            f"multiples of 32. Received stage shapes: {[tuple(s.shape[1:]) for s in stages]}"
        )
    strides = list(STAGE_STRIDES)

    if variant == "vanilla":
        s5 = stages[-1]
        x = keras.layers.Conv2D(strides[-1] ** 2, 1, name="vanilla_conv")(s5)
        return {"depth_logits": DepthToSpace(strides[-1], name=names.DEPTH_LOGITS)(x)}

    context = "local" if variant == "local" else "global"
    markov = variant == "markov"
    outputs = {}
    attention_parts = []
    for direction in VARIANT_DIRECTIONS[variant]:
        maps = d2s_maps(stages, strides, name=names.d2s_module(direction), context=context)
        outputs[f"{direction}_attention"] = attention_maps(maps, direction, markov=markov)
        attention_parts.append(outputs[f"{direction}_attention"])

    outputs["features"] = d2s_maps(stages, strides, name=names.d2s_module("feature"), context=context,
                                   output_activation=False, output_name="features")
    x = concatenate_maps(attention_parts, name=names.ATTENTION_INPUTS)
    fusion = keras.layers.Conv2D if _STOCK_LAYERS.get() else BlockConvolution
    outputs["attention_logits"] = fusion(len(stages), FUSION_KERNEL, padding="same", name=names.FUSION_LOGITS)(x)
    outputs["attention"] = MapSoftmax(name=names.ATTENTION)(outputs["attention_logits"])
    outputs["depth_logits"] = AttentionFusion(name=names.DEPTH_LOGITS)(
        [outputs["attention"], outputs["features"]]
    )
    return outputs
