"""The attention wiring of Eq. 1: which stages each attention map may see."""

import numpy as np
import pytest
from conftest import TINY_STAGE_SHAPES, random_images, random_stages

from banet_tf import build_banet, build_banet_head, expose_intermediates

N = len(TINY_STAGE_SHAPES)


def _predict(head, stages):
    return {k: np.asarray(v) for k, v in head(stages, training=False).items()}


def _perturbed(stages, j, rng):
    out = list(stages)
    out[j] = stages[j] + rng.normal(size=stages[j].shape).astype("float32")
    return out


def _dependencies(variant, key, rng):
    """For map `key` (B, H, W, N): deps[i] = set of stages j whose perturbation changes channel i."""
    head = build_banet_head(variant, TINY_STAGE_SHAPES)
    stages = random_stages(rng)
    reference = _predict(head, stages)[key]
    deps = [set() for _ in range(reference.shape[-1])]
    for j in range(N):
        changed = _predict(head, _perturbed(stages, j, rng))[key]
        for i in range(reference.shape[-1]):
            if np.max(np.abs(changed[..., i] - reference[..., i])) > 1e-6:
                deps[i].add(j)
    return deps


@pytest.mark.parametrize("variant", ["full", "forward", "local"])
def test_forward_attention_sees_stages_up_to_i(variant, rng):
    deps = _dependencies(variant, "forward_attention", rng)
    assert deps == [set(range(i + 1)) for i in range(N)]


@pytest.mark.parametrize("variant", ["full", "backward", "local"])
def test_backward_attention_sees_stages_from_i_on(variant, rng):
    deps = _dependencies(variant, "backward_attention", rng)
    assert deps == [set(range(i, N)) for i in range(N)]


def test_markov_attention_sees_neighbouring_stage_only(rng):
    forward = _dependencies("markov", "forward_attention", rng)
    backward = _dependencies("markov", "backward_attention", rng)
    assert forward == [{0}] + [{i - 1, i} for i in range(1, N)]
    assert backward == [{i, i + 1} for i in range(N - 1)] + [{N - 1}]


def test_feature_maps_are_stage_wise(rng):
    assert _dependencies("full", "features", rng) == [{i} for i in range(N)]


@pytest.mark.parametrize("variant", ["full", "markov", "forward", "backward", "local"])
def test_prediction_depends_on_every_stage(variant, rng):
    assert _dependencies(variant, "depth_logits", rng) == [set(range(N))]


def test_vanilla_depends_on_s5_only(rng):
    assert _dependencies("vanilla", "depth_logits", rng) == [{N - 1}]


@pytest.mark.parametrize(
    "variant, keys",
    [
        ("full", {"forward_attention", "backward_attention"}),
        ("forward", {"forward_attention"}),
        ("backward", {"backward_attention"}),
    ],
)
def test_directional_variants_have_only_their_attention(variant, keys):
    head = build_banet_head(variant, TINY_STAGE_SHAPES)
    assert {"forward_attention", "backward_attention"} & set(head.output) == keys


@pytest.mark.parametrize("variant", ["full", "markov", "local"])
def test_intermediates_follow_equations_2_and_3(variant, rng):
    """A sums to one per pixel, and depth = sigmoid(sum_i A_i * f_i) * max_depth."""
    model = build_banet(variant, backbone="mobilenet_v2", input_size=(64, 64), max_depth=50.0, outputs="all")
    out = {k: v for k, v in model(random_images(rng), training=False).items()}
    attention, features = np.asarray(out["attention"]), np.asarray(out["features"])
    assert attention.shape == features.shape == (2, 64, 64, 5)
    np.testing.assert_allclose(attention.sum(axis=-1), 1.0, atol=1e-5)
    logits = np.asarray(out["attention_logits"])
    softmax = np.exp(logits - logits.max(-1, keepdims=True))
    np.testing.assert_allclose(attention, softmax / softmax.sum(-1, keepdims=True), atol=1e-6)
    d_u = (attention * features).sum(axis=-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(out["depth_logits"]), d_u, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["depth"]), 50.0 / (1.0 + np.exp(-d_u)), rtol=1e-5)
    assert [tuple(s.shape[1:3]) for s in out["stages"]] == [(32, 32), (16, 16), (8, 8), (4, 4), (2, 2)]


def test_expose_intermediates_shares_weights_with_the_model(rng):
    model = build_banet("forward", backbone="mobilenet_v2", input_size=(64, 64))
    intermediates = expose_intermediates(model)
    images = random_images(rng)
    np.testing.assert_array_equal(
        np.asarray(model(images, training=False)), np.asarray(intermediates(images, training=False)["depth"])
    )
    assert set(intermediates.output) == {
        "depth", "stages", "features", "forward_attention", "attention_logits", "attention", "depth_logits"
    }


def test_head_rejects_stages_at_wrong_strides():
    with pytest.raises(ValueError, match=r"five stages at strides \(2, 4, 8, 16, 32\).*\(8, 8, 6\)"):
        build_banet_head("full", ((32, 32, 3), (16, 16, 4), (8, 8, 5), (8, 8, 6), (2, 2, 7)))


@pytest.mark.parametrize("direction,markov", [("forward", False), ("backward", False), ("forward", True),
                                              ("backward", True)])
def test_directional_attention_is_the_papers_separate_convolutions(direction, markov, rng):
    """One assembled n -> n convolution equals the n separate 9x9 convolutions of Eq. 1."""
    import tensorflow as tf

    from banet_tf.layers import DirectionalAttention, attention_inputs

    layer = DirectionalAttention(direction, markov=markov)
    maps = rng.normal(size=(2, 24, 40, N)).astype("float32")
    layer.build(maps.shape)
    for bias in layer.biases:  # non-zero biases, so a mix-up shows
        bias.assign(rng.normal(size=(1,)).astype("float32"))
    out = np.asarray(layer(maps))
    for i in range(N):
        lo, hi = attention_inputs(N, i, direction, markov)
        expected = tf.nn.conv2d(maps[..., lo:hi], layer.kernels[i], 1, "SAME") + layer.biases[i]
        np.testing.assert_allclose(out[..., i], np.asarray(expected)[..., 0], rtol=1e-5, atol=1e-5)
    # The paper's parameters, no more: 81 weights per visible map and one bias per a_i.
    visible = sum(hi - lo for lo, hi in (attention_inputs(N, i, direction, markov) for i in range(N)))
    assert sum(int(np.prod(w.shape)) for w in layer.trainable_weights) == 81 * visible + N


@pytest.mark.parametrize("size,kernel,channels,block", [
    ((24, 40), 9, (5, 5), 2),   # the attention's shape
    ((16, 24), 3, (10, 5), 2),  # a kernel smaller than two blocks
    ((16, 24), 9, (2, 3), 4),
    ((8, 12), 5, (1, 1), 2),
    ((7, 9), 9, (5, 5), 2),     # odd sides: the plain convolution
    ((16, 24), 9, (5, 5), (2, 4)),  # rectangular blocks, as the model runs them
    ((8, 24), 9, (3, 2), (1, 4)),
    ((16, 32), 5, (2, 2), (4, 8)),
    ((6, 20), 9, (5, 5), (2, 8)),   # columns that do not divide: the plain convolution
])
def test_convolution_on_space_to_depth_blocks_is_the_plain_convolution(size, kernel, channels, block, rng):
    import tensorflow as tf

    from banet_tf.layers import conv_same_on_blocks

    x = rng.normal(size=(2, *size, channels[0])).astype("float32")
    weights = rng.normal(size=(kernel, kernel, *channels)).astype("float32")
    bias = rng.normal(size=(channels[1],)).astype("float32")
    expected = np.asarray(tf.nn.conv2d(x, weights, 1, "SAME") + bias)
    got = np.asarray(conv_same_on_blocks(tf.constant(x), tf.constant(weights), tf.constant(bias), block))
    # Float32 sums of up to 405 products of unit normals, in another order.
    np.testing.assert_allclose(got, expected, atol=5e-5, rtol=1e-5)


def test_mapwise_convolution_is_one_convolution_per_map(rng):
    import tensorflow as tf

    from banet_tf.layers import MapwiseConvolution

    layer = MapwiseConvolution(9)
    maps = rng.normal(size=(2, 24, 40, N)).astype("float32")
    layer.build(maps.shape)
    for bias in layer.biases:
        bias.assign(rng.normal(size=(1,)).astype("float32"))
    out = np.asarray(layer(maps))
    for i in range(N):
        expected = tf.nn.conv2d(maps[..., i:i + 1], layer.kernels[i], 1, "SAME") + layer.biases[i]
        np.testing.assert_allclose(out[..., i], np.asarray(expected)[..., 0], rtol=1e-5, atol=1e-5)
    assert sum(int(np.prod(w.shape)) for w in layer.trainable_weights) == N * (81 + 1)


@pytest.mark.parametrize("size", [(24, 40), (10, 14)])  # blocks, and the dense fallback
@pytest.mark.parametrize("inputs", ["mapwise", "markov-forward", "markov-backward", "forward", "backward"])
def test_attention_convolution_gradients_are_those_of_the_separate_convolutions(size, inputs, rng):
    """The grouped convolution has no CPU gradient in TensorFlow; its own must be exact."""
    import tensorflow as tf

    from banet_tf.layers import attention_inputs, directional_attention

    if inputs == "mapwise":
        ranges = [(i, i + 1) for i in range(N)]
    else:
        ranges = [attention_inputs(N, i, inputs.split("-")[-1], markov="markov" in inputs) for i in range(N)]
    maps = tf.constant(rng.normal(size=(2, *size, N)).astype("float32"))
    kernels = [tf.constant(rng.normal(size=(9, 9, hi - lo, 1)).astype("float32")) for lo, hi in ranges]
    biases = [tf.constant(rng.normal(size=(1,)).astype("float32")) for _ in range(N)]
    weights = tf.constant(rng.normal(size=(2, *size, N)).astype("float32"))  # a loss that weighs every output

    def gradients(fn):
        with tf.GradientTape() as tape:
            tape.watch([maps, *kernels, *biases])
            loss = tf.reduce_sum(fn() * weights)
        return tape.gradient(loss, [maps, *kernels, *biases])

    def separate():
        return tf.concat([tf.nn.conv2d(maps[..., lo:hi], kernel, 1, "SAME") + bias
                          for kernel, bias, (lo, hi) in zip(kernels, biases, ranges, strict=True)], axis=-1)

    np.testing.assert_allclose(np.asarray(directional_attention(maps, kernels, biases, ranges)),
                               np.asarray(separate()), rtol=1e-4, atol=1e-4)
    got_gradients = gradients(lambda: directional_attention(maps, kernels, biases, ranges))
    for got, expected in zip(got_gradients, gradients(separate), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("block", [(4, 2), (2, 3), (0, 4)])
def test_a_block_whose_columns_are_no_multiple_of_its_rows_is_refused(block):
    from banet_tf.layers import block_shape

    with pytest.raises(ValueError, match=r"columns must be a positive multiple of its rows.*block="):
        block_shape(block)


def test_the_softmax_and_fusion_on_planes_are_the_plain_ones(rng):
    """Eq. 2 and Eq. 3 as element-wise ops between planes: the same values, stable for large logits."""
    import tensorflow as tf

    from banet_tf.layers import MapSoftmax, fuse_attention

    logits = rng.normal(scale=300.0, size=(2, 8, 12, N)).astype("float32")  # exp would overflow unshifted
    attention = np.asarray(MapSoftmax()(logits))
    assert np.isfinite(attention).all()
    np.testing.assert_allclose(attention, np.asarray(tf.nn.softmax(logits, axis=-1)), atol=1e-6)
    features = rng.normal(size=logits.shape).astype("float32")
    np.testing.assert_allclose(np.asarray(fuse_attention(tf.constant(attention), tf.constant(features))),
                               (attention * features).sum(-1, keepdims=True), rtol=1e-5, atol=1e-6)


def test_map_addition_is_addition(rng):
    import keras

    from banet_tf.layers import MapAddition

    stacks = [rng.normal(size=(2, 8, 12, N)).astype("float32") for _ in range(3)]
    np.testing.assert_allclose(np.asarray(MapAddition()(stacks)), np.asarray(keras.layers.Add()(stacks)),
                               rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="stacks of one shape"):
        MapAddition().compute_output_shape([(2, 8, 12, N), (2, 8, 12, N - 1)])


def test_map_batch_normalization_is_batch_normalization(rng):
    """Its inference runs on planes; in training and inference it is the stock BN."""
    import keras

    from banet_tf.layers import MapBatchNormalization

    x = rng.normal(loc=0.3, scale=2.0, size=(4, 8, 12, N)).astype("float32")
    ours, stock = MapBatchNormalization(), keras.layers.BatchNormalization()
    ours.build(x.shape)
    stock.build(x.shape)
    weights = [rng.uniform(0.5, 1.5, N), rng.uniform(-0.2, 0.2, N), rng.uniform(-0.2, 0.2, N),
               rng.uniform(0.5, 1.5, N)]  # gamma, beta, moving mean, moving variance
    for layer in (ours, stock):
        layer.set_weights([w.astype("float32") for w in weights])
    np.testing.assert_allclose(np.asarray(ours(x, training=False)), np.asarray(stock(x, training=False)),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ours(x, training=True)), np.asarray(stock(x, training=True)),
                               rtol=1e-5, atol=1e-5)
    for a, b in zip(ours.get_weights(), stock.get_weights(), strict=True):  # the moving statistics moved alike
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert not np.allclose(ours.get_weights()[2], weights[2])
    ours.trainable = False  # a frozen BN normalises with its moving statistics, as the stock one does
    stock.trainable = False
    np.testing.assert_allclose(np.asarray(ours(x, training=True)), np.asarray(stock(x, training=True)),
                               rtol=1e-5, atol=1e-5)
