"""The tf_keras rebuild that QAT starts from computes the Keras 3 model's function."""

import os
import sys

import numpy as np
import pytest

from banet_tf.models.estimator import build_banet


def _with_statistics(model, seed=0):
    """Non-trivial BN statistics and affine parameters, as a trained model has."""
    rng = np.random.default_rng(seed)
    import keras

    for layer in model._flatten_layers():
        if isinstance(layer, keras.layers.BatchNormalization):
            for weight in layer.weights:
                name = weight.path.split("/")[-1]
                low, high = {"moving_variance": (0.5, 2.0), "gamma": (0.5, 1.5)}.get(name, (-0.2, 0.2))
                weight.assign(rng.uniform(low, high, weight.shape).astype("float32"))
    return model


# The plain rebuild runs the same ops (bit-identical here). The affine one (for QAT) reorders each BN's
# arithmetic, a float32 rounding change that a randomly initialised ResNet50's exploding activations
# amplify past 1e-5; it is checked on the backbones whose activations stay at a trained net's scale.
@pytest.mark.parametrize("variant,backbone,affine", [
    ("full", "mobilenet_v2", False), ("markov", "densenet121", False), ("local", "resnet50", False),
    ("vanilla", "mobilenet_v2", False), ("full", "mobilenet_v2", True), ("markov", "densenet121", True),
    ("forward", "mobilenet_v2", True)])
def test_tf_keras_rebuild_matches_keras3(variant, backbone, affine):
    from banet_tf.deploy.qat.rewrite import to_tf_keras

    model = _with_statistics(build_banet(variant, backbone, (64, 96), max_depth=80.0))
    tk_model = to_tf_keras(model, affine=affine)
    # One flat graph (tfmot cannot quantize nested models), every layer name kept.
    assert not any(hasattr(layer, "layers") for layer in tk_model.layers)
    if not affine:
        assert tk_model.count_params() == model.count_params()
        assert {layer.name for layer in tk_model.layers} >= {"depth_logits", "depth", "preprocessing"}
    images = np.random.default_rng(1).uniform(0, 255, (2, 64, 96, 3)).astype(np.float32)
    a = np.asarray(model(images, training=False))
    b = np.asarray(tk_model(images, training=False))
    # Agreement to 1e-5 of the output range (the sigmoid before scaling to 80 m).
    np.testing.assert_allclose(b / 80.0, a / 80.0, atol=1e-5, rtol=0)
    assert a.std() > 0.01  # a non-degenerate output, so the comparison means something


def test_affine_rewrite_leaves_only_the_foldable_batchnorms():
    import tf_keras

    from banet_tf.deploy.qat.rewrite import to_tf_keras

    tk_model = to_tf_keras(build_banet("full", "mobilenet_v2", (64, 96)), affine=True)
    by_name = {layer.name: layer for layer in tk_model.layers}
    assert isinstance(by_name["preprocessing"], tf_keras.layers.Conv2D)
    assert isinstance(by_name["d2s_forward_1_bn"], tf_keras.layers.DepthwiseConv2D)
    for layer in tk_model.layers:
        if isinstance(layer, tf_keras.layers.BatchNormalization):
            producer = layer.inbound_nodes[0].inbound_layers
            assert isinstance(producer, (tf_keras.layers.Conv2D, tf_keras.layers.DepthwiseConv2D)), layer.name
            assert not layer.trainable


def test_the_rebuild_does_not_pull_tfmot_into_a_keras3_process():
    import banet_tf.deploy.legacy  # noqa: F401
    import banet_tf.deploy.qat.rewrite  # noqa: F401

    assert "tensorflow_model_optimization" not in sys.modules
    assert os.environ.get("TF_USE_LEGACY_KERAS") in (None, "", "0")
