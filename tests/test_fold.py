"""The export's fold of the D2S modules' output BNs (`banet_tf.deploy.fold`): what it folds, and when.

That the folded head computes the paper's equations is `tests/test_reference.py`'s; its LiteRT form is
`tests/test_fast_head.py`'s.
"""

import numpy as np
from conftest import TINY_STAGE_SHAPES, random_stages

from banet_tf import build_banet_head
from banet_tf.deploy.fold import describe, fold_output_batchnorms


def test_the_attention_modules_output_bns_are_folded_and_the_rest_kept():
    head = build_banet_head("full", TINY_STAGE_SHAPES)
    report = fold_output_batchnorms(head)
    assert report == {"folded": ["d2s_forward_out_bn", "d2s_backward_out_bn"], "kept": {}}
    layers = {layer.name: layer for layer in head.layers}
    assert [layers[f"d2s_forward_{i}_conv"].output_bn_fold.map_index for i in range(1, 6)] == [0, 1, 2, 3, 4]
    assert layers["d2s_forward_context_upsample"].output_bn_fold.batchnorm is layers["d2s_forward_out_bn"]
    assert layers["d2s_feature_1_conv"].output_bn_fold is None  # the feature modules have no output BN
    assert fold_output_batchnorms(head) == {"folded": [], "kept": {}}  # folded once
    assert describe(report) == "folded d2s_forward_out_bn, d2s_backward_out_bn"
    assert fold_output_batchnorms(build_banet_head("vanilla", TINY_STAGE_SHAPES)) == {"folded": [], "kept": {}}


def test_a_head_of_stock_layers_keeps_its_output_bns_and_says_why():
    from banet_tf.models.head import stock_layers

    with stock_layers():
        head = build_banet_head("forward", TINY_STAGE_SHAPES)
    report = fold_output_batchnorms(head)
    assert report["folded"] == []
    assert "d2s_forward_1_conv" in report["kept"]["d2s_forward_out_bn"]
    assert "kept d2s_forward_out_bn (not the project's layers: d2s_forward_1_conv" in describe(report)


def test_training_folds_only_where_the_bn_computes_its_inference_map(rng):
    """In training a BN normalises with the batch's statistics, which no fold can know."""
    head = build_banet_head("local", TINY_STAGE_SHAPES)
    for layer in head.layers:
        if layer.name.endswith("_out_bn"):
            gamma, beta, mean, variance = layer.get_weights()
            layer.set_weights([gamma * 1.5, beta + 0.3, mean + 0.2, variance * 2])
    stages = random_stages(rng)
    before = np.asarray(head(stages, training=True)["depth_logits"])
    fold_output_batchnorms(head)
    after = np.asarray(head(stages, training=True)["depth_logits"])
    np.testing.assert_allclose(after, before, atol=1e-5, rtol=1e-5)
    inference = np.asarray(head(stages, training=False)["depth_logits"])
    assert np.abs(inference - before).max() > 1e-3
    # A frozen BN computes its inference map in training too, and so do the layers it is folded into:
    # with every BN frozen, training computes what inference does.
    import keras

    for layer in head.layers:
        if isinstance(layer, keras.layers.BatchNormalization):
            layer.trainable = False
    np.testing.assert_allclose(np.asarray(head(stages, training=True)["depth_logits"]), inference, atol=1e-5,
                               rtol=1e-5)
