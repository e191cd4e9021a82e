"""`banet_tf.fast.planes`: Eq. 2's softmax, Eq. 3's fusion, the map sums and BNs on planes are the plain ops."""

import numpy as np
import pytest
from conftest import TINY_STAGE_SHAPES

N = len(TINY_STAGE_SHAPES)


def test_the_softmax_and_fusion_on_planes_are_the_plain_ones(rng):
    """Eq. 2 and Eq. 3 as element-wise ops between planes: the same values, stable for large logits."""
    import tensorflow as tf

    from banet_tf.fast.planes import fuse_attention
    from banet_tf.layers import MapSoftmax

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


@pytest.mark.parametrize("name,channels", [("MapBatchNormalization", N), ("StageBatchNormalization", 24)])
def test_the_heads_batch_normalizations_are_batch_normalization(name, channels, rng):
    """Their inference runs on planes (the maps') or as a 1x1 depthwise convolution (the stages'); in training
    and inference each is the stock BN."""
    import keras

    from banet_tf import layers

    x = rng.normal(loc=0.3, scale=2.0, size=(4, 8, 12, channels)).astype("float32")
    ours, stock = getattr(layers, name)(), keras.layers.BatchNormalization()
    ours.build(x.shape)
    stock.build(x.shape)
    n = channels
    weights = [rng.uniform(0.5, 1.5, n), rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n),
               rng.uniform(0.5, 1.5, n)]  # gamma, beta, moving mean, moving variance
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


@pytest.mark.parametrize("cells,factor", [((2, 3, N), 32), ((3, 5, 2), 4), ((1, 4, 1), 8)])
def test_the_context_upsampling_is_bilinear_upsampling(cells, factor, rng):
    """Two matrix products, the same function as Keras' bilinear UpSampling2D (half-pixel centres, clamped edges)."""
    import keras

    from banet_tf.layers import ContextUpsampling

    x = rng.normal(size=(2, *cells)).astype("float32")
    expected = np.asarray(keras.layers.UpSampling2D(factor, interpolation="bilinear")(x))
    np.testing.assert_allclose(np.asarray(ContextUpsampling(factor)(x)), expected, rtol=1e-5, atol=1e-5)
    assert ContextUpsampling.from_config(ContextUpsampling(factor).get_config()).factor == factor


@pytest.mark.parametrize("size,pool", [((64, 96, N), 32), ((8, 12, 2), 4), ((6, 3, 1), 3)])
def test_the_context_pooling_is_average_pooling(size, pool, rng):
    import keras

    from banet_tf.layers import ContextPooling

    x = rng.normal(size=(2, *size)).astype("float32")
    expected = np.asarray(keras.layers.AveragePooling2D(pool)(x))
    np.testing.assert_allclose(np.asarray(ContextPooling(pool)(x)), expected, rtol=1e-5, atol=1e-6)
    assert ContextPooling.from_config(ContextPooling(pool).get_config()).pool == pool
