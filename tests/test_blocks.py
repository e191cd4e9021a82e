"""`banet_tf.fast.blocks`: the attention's convolutions on blocks are Eq. 1's separate convolutions.

Values and gradients, for every input pattern the variants use (forward,
backward, Markov, the local context's one map each), on blocks and in the
plain fallback.
"""

import numpy as np
import pytest
from conftest import TINY_STAGE_SHAPES

N = len(TINY_STAGE_SHAPES)


@pytest.mark.parametrize("direction,markov", [("forward", False), ("backward", False), ("forward", True),
                                              ("backward", True)])
@pytest.mark.parametrize("block", [(2, 4), (4, 4)])
def test_directional_attention_is_the_papers_separate_convolutions(direction, markov, block, rng):
    """One assembled n -> n convolution equals the n separate 9x9 convolutions of Eq. 1, in either block form."""
    import tensorflow as tf

    from banet_tf.layers import DirectionalAttention, attention_inputs

    layer = DirectionalAttention(direction, markov=markov, block=block)
    assert DirectionalAttention.from_config(layer.get_config()).block == block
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
    ((16, 24), 3, (10, 5), (1, 2)),  # the fusion's shape on 1x2 blocks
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

    from banet_tf.fast.blocks import conv_same_on_blocks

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


@pytest.mark.parametrize("size,block,grouped,split", [((24, 40), (2, 4), True, True), ((24, 40), (4, 4), True, True),
                                                      ((24, 40), (4, 4), False, True), ((24, 40), (2, 4), False, False),
                                                      ((24, 40), (4, 4), True, False),
                                                      ((10, 14), (2, 4), True, True)])  # the forms
# the export chooses from, and the dense fallback
@pytest.mark.parametrize("inputs", ["mapwise", "markov-forward", "markov-backward", "forward", "backward"])
def test_attention_convolution_gradients_are_those_of_the_separate_convolutions(size, block, grouped, split, inputs,
                                                                                rng):
    """The grouped convolution has no CPU gradient in TensorFlow; its own must be exact."""
    import tensorflow as tf

    from banet_tf.fast.blocks import directional_attention
    from banet_tf.layers import attention_inputs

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

    def formed():
        return directional_attention(maps, kernels, biases, ranges, block=block, grouped=grouped, split=split)

    np.testing.assert_allclose(np.asarray(formed()), np.asarray(separate()), rtol=1e-4, atol=1e-4)
    got_gradients = gradients(formed)
    for got, expected in zip(got_gradients, gradients(separate), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("block", [(4, 2), (2, 3), (0, 4)])
def test_a_block_whose_columns_are_no_multiple_of_its_rows_is_refused(block):
    from banet_tf.fast.blocks import block_shape

    with pytest.raises(ValueError, match=r"columns must be a positive multiple of its rows.*block="):
        block_shape(block)


def test_block_convolution_is_the_stock_convolution(rng):
    """The fusion convolution on 1x4 blocks: a Conv2D's weights, values and gradients (and the plain fallback)."""
    import keras
    import tensorflow as tf

    from banet_tf.layers import BlockConvolution

    for size in ((8, 24), (8, 22)):  # 22 columns do not divide by 4: the plain convolution
        x = tf.constant(rng.normal(size=(2, *size, 10)).astype("float32"))
        ours = BlockConvolution(5, 3, padding="same")
        stock = keras.layers.Conv2D(5, 3, padding="same")
        ours.build(x.shape)
        stock.build(x.shape)
        assert [tuple(w.shape) for w in ours.weights] == [tuple(w.shape) for w in stock.weights]
        # Weights of unit output variance: the loss's sin(y) turns the float32 rounding of a large y (which
        # differs between the two computations and between CPUs' kernels) into gradient differences.
        weights = [(rng.normal(size=(3, 3, 10, 5)) / np.sqrt(90)).astype("float32"),
                   rng.normal(size=(5,)).astype("float32")]
        ours.set_weights(weights)
        stock.set_weights(weights)
        results = []
        for layer in (ours, stock):
            with tf.GradientTape() as tape:
                tape.watch(x)
                y = layer(x)
                loss = tf.reduce_sum(y * tf.sin(y))
            results.append([y, *tape.gradient(loss, [x, *layer.trainable_weights])])
        for a, b in zip(*results, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
    restored = BlockConvolution.from_config(ours.get_config())
    assert restored.block == (1, 4)


@pytest.mark.parametrize("kwargs", [{"kernel_size": 2}, {"kernel_size": (3, 5)}, {"strides": 2},
                                    {"padding": "valid"}, {"dilation_rate": 2}])
def test_a_block_convolution_it_cannot_compute_is_refused(kwargs):
    from banet_tf.layers import BlockConvolution

    arguments = {"filters": 5, "kernel_size": 3, "padding": "same", **kwargs}
    with pytest.raises(ValueError, match="BlockConvolution needs"):
        BlockConvolution(**arguments)


@pytest.mark.parametrize("block", [2, 4, 8])
def test_the_integer_only_forms_are_the_plain_moves_and_softmax(block, rng):
    """Under `integer_forms()` D2S and S2D are a reshape, a 4-D transpose and a reshape, and Eq. 2's softmax is
    one softmax over the maps: the same values, and none of the ops an integer quantizer leaves float."""
    import tensorflow as tf

    from banet_tf.fast import integer
    from banet_tf.layers import MapSoftmax

    x = rng.normal(size=(2, 3, 5, block * block * 3)).astype("float32")
    image = rng.normal(size=(2, 3 * block, 5 * block, 3)).astype("float32")
    logits = rng.normal(size=(2, 6, 10, 5)).astype("float32") * 4
    with integer.integer_forms():
        assert integer.active()
        moved = integer.depth_to_space(x, block), integer.space_to_depth(image, block)
        softmax = MapSoftmax()(logits)
        graph = tf.function(lambda t: integer.depth_to_space(t, block)).get_concrete_function(
            tf.TensorSpec((1, 3, 5, block * block * 3))).graph
    assert not integer.active()
    np.testing.assert_array_equal(moved[0], tf.nn.depth_to_space(x, block))
    np.testing.assert_array_equal(moved[1], tf.nn.space_to_depth(image, block))
    np.testing.assert_allclose(softmax, MapSoftmax()(logits), rtol=1e-6, atol=1e-7)
    assert "DepthToSpace" not in {op.type for op in graph.get_operations()}
