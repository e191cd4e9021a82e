"""The head against the paper's equations computed directly in numpy, with the model's own weights.

Nothing here uses the model's layers to compute: batch normalisation,
convolutions, depth-to-space, the global context's pooling, FC and bilinear
upsampling, Eq. 1's attention maps (each a_i over its own stages), the fusion
conv, the softmax and Eq. 3 are written out from their definitions. Whatever
formulation the graph uses (assembled kernels, packed maps), it must compute
this function.
"""

import numpy as np
import pytest
from conftest import TINY_STAGE_SHAPES, random_stages

from banet_tf import build_banet_head
from banet_tf.config import VARIANTS
from banet_tf.layers import attention_inputs

STRIDES = (2, 4, 8, 16, 32)
N = len(STRIDES)


def batch_norm(x, layer, channel=None):
    """BN with `layer`'s statistics; `channel`: the one channel of a packed BN that applies to `x`."""
    gamma, beta, mean, variance = layer.get_weights()
    if channel is not None:
        gamma, beta, mean, variance = (p[channel:channel + 1] for p in (gamma, beta, mean, variance))
    return (x - mean) / np.sqrt(variance + layer.epsilon) * gamma + beta


def relu(x):
    return np.maximum(x, 0.0)


def conv_same(x, kernel, bias=None):
    """Stride-1 cross-correlation with zero padding k // 2 (TensorFlow's SAME for odd k)."""
    k = kernel.shape[0]
    pad = k // 2
    padded = np.pad(x, [(0, 0), (pad, pad), (pad, pad), (0, 0)])
    h, w = x.shape[1:3]
    out = np.zeros((*x.shape[:3], kernel.shape[-1]))
    for dy in range(k):
        for dx in range(k):
            out += np.einsum("bhwc,cd->bhwd", padded[:, dy:dy + h, dx:dx + w], kernel[dy, dx])
    return out if bias is None else out + bias


def depth_to_space(x, b):
    batch, h, w, c = x.shape
    x = x.reshape(batch, h, w, b, b, c // (b * b))
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(batch, h * b, w * b, c // (b * b))


def upsample_bilinear(x, factor):
    """Bilinear upsampling with half-pixel centres, edges clamped."""
    def along(x, axis):
        n = x.shape[axis]
        source = (np.arange(n * factor) + 0.5) / factor - 0.5
        low = np.floor(source)
        frac = source - low
        lo = np.clip(low, 0, n - 1).astype(int)
        hi = np.clip(low + 1, 0, n - 1).astype(int)
        shape = [1] * x.ndim
        shape[axis] = -1
        return np.take(x, lo, axis) * (1 - frac.reshape(shape)) + np.take(x, hi, axis) * frac.reshape(shape)

    return along(along(x, 1), 2)


def d2s_module(head, stage, stride, role, i, context, output_activation):
    """D(s_i) of Fig. 2 for stage i (0-based) of `role`: BN, ReLU, 1x1 conv to stride^2 channels,
    depth-to-space, + context, (BN, ReLU). Map i's weights are read out of the role's packed layers."""
    name = f"d2s_{role}"
    x = relu(batch_norm(stage, head.get_layer(f"{name}_{i + 1}_bn")))
    local_map = depth_to_space(conv_same(x, head.get_layer(f"{name}_{i + 1}_conv").get_weights()[0]), stride)
    if context == "global":
        batch, h, w, _ = local_map.shape
        pooled = local_map.reshape(batch, h // 32, 32, w // 32, 32).mean(axis=(2, 4))
        kernel, bias = head.get_layer(f"{name}_context_fc").get_weights()  # all N FCs, depthwise
        cells = pooled[0].size
        kernel, bias = kernel[:, :, i, :].reshape(cells, cells), bias[i * cells:(i + 1) * cells]
        cells = relu(pooled.reshape(batch, -1) @ kernel + bias).reshape(batch, h // 32, w // 32, 1)
        context_map = upsample_bilinear(cells, 32)
    else:
        layer = head.get_layer(f"{name}_context_conv")  # the role's N 9x9s, conv i on map i
        context_map = conv_same(local_map, np.asarray(layer.kernels[i]), np.asarray(layer.biases[i]))
    x = local_map + context_map
    return relu(batch_norm(x, head.get_layer(f"{name}_out_bn"), channel=i)) if output_activation else x


def reference_head(head, stages, variant):
    """`{"depth_logits", ...}` of the head of `variant`, from Eq. 1-3."""
    if variant == "vanilla":
        kernel, bias = head.get_layer("vanilla_conv").get_weights()
        return {"depth_logits": depth_to_space(conv_same(stages[-1], kernel, bias), 32)}
    context = "local" if variant == "local" else "global"
    markov = variant == "markov"
    directions = {"full": ("forward", "backward"), "markov": ("forward", "backward"),
                  "local": ("forward", "backward"), "forward": ("forward",), "backward": ("backward",)}[variant]
    out, parts = {}, []
    for direction in directions:
        maps = [d2s_module(head, s, b, direction, i, context, True)
                for i, (s, b) in enumerate(zip(stages, STRIDES, strict=True))]
        layer = head.get_layer(f"{direction}_attention")
        kernels = [np.asarray(k) for k in layer.kernels]
        biases = [np.asarray(b) for b in layer.biases]
        attention = []
        for i in range(N):  # Eq. 1: a_i is a 9x9 conv over s_lo..s_hi-1 only
            lo, hi = attention_inputs(N, i, direction, markov)
            attention.append(conv_same(np.concatenate(maps[lo:hi], axis=-1), kernels[i], biases[i]))
        out[f"{direction}_attention"] = np.concatenate(attention, axis=-1)
        parts.append(out[f"{direction}_attention"])
    features = np.concatenate([d2s_module(head, s, b, "feature", i, context, False)
                               for i, (s, b) in enumerate(zip(stages, STRIDES, strict=True))], axis=-1)
    logits = conv_same(np.concatenate(parts, axis=-1), *head.get_layer("attention_logits").get_weights())
    weights = np.exp(logits - logits.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)  # Eq. 2's softmax over the N stages
    out.update(features=features, attention_logits=logits, attention=weights,
               depth_logits=(weights * features).sum(-1, keepdims=True))  # Eq. 3
    return out


def _randomise_batchnorms(head, rng):
    import keras

    for layer in head.layers:
        if isinstance(layer, keras.layers.BatchNormalization):
            gamma, beta, mean, variance = layer.get_weights()
            layer.set_weights([rng.uniform(0.5, 1.5, gamma.shape), rng.normal(0, 0.2, beta.shape),
                               rng.normal(0, 0.2, mean.shape), rng.uniform(0.5, 2.0, variance.shape)])


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_head_computes_the_papers_equations(variant, rng):
    head = build_banet_head(variant, TINY_STAGE_SHAPES)
    _randomise_batchnorms(head, rng)
    for layer in head.layers:  # non-zero biases everywhere, so a dropped bias shows
        for weight in layer.weights:
            if weight.path.endswith("bias") or "/bias_" in weight.path:
                weight.assign(rng.normal(0, 0.3, weight.shape).astype("float32"))
    stages = random_stages(rng)
    got = {k: np.asarray(v) for k, v in head(stages, training=False).items()}
    expected = reference_head(head, [s.astype(np.float64) for s in stages], variant)
    assert set(expected) <= set(got)
    for name, value in expected.items():
        np.testing.assert_allclose(got[name], value, atol=1e-5, rtol=1e-5, err_msg=f"{variant}: {name}")
    assert np.std(expected["depth_logits"]) > 1e-3  # a non-degenerate output


@pytest.mark.parametrize("variant", [v for v in VARIANTS if v != "vanilla"])
def test_the_head_with_its_output_bns_folded_computes_the_papers_equations(variant, rng):
    """The export's fold (`banet_tf.deploy.fold`), with a negative and a zero BN scale among the maps."""
    from banet_tf.deploy.fold import fold_output_batchnorms

    head = build_banet_head(variant, TINY_STAGE_SHAPES)
    _randomise_batchnorms(head, rng)
    for layer in head.layers:
        for weight in layer.weights:
            if weight.path.endswith("bias") or "/bias_" in weight.path:
                weight.assign(rng.normal(0, 0.3, weight.shape).astype("float32"))
        if layer.name.endswith("_out_bn"):
            gamma, *rest = layer.get_weights()
            layer.set_weights([np.array([1.2, -0.7, 0.0, 0.9, 1.1], "float32"), *rest])
    report = fold_output_batchnorms(head)
    assert report["folded"] == [layer.name for layer in head.layers if layer.name.endswith("_out_bn")] != []
    stages = random_stages(rng)
    got = {k: np.asarray(v) for k, v in head(stages, training=False).items()}
    expected = reference_head(head, [s.astype(np.float64) for s in stages], variant)
    for name, value in expected.items():
        np.testing.assert_allclose(got[name], value, atol=1e-5, rtol=1e-5, err_msg=f"{variant}: {name}")
