"""The quantized depth's scale correction: the final constant scaled, nothing else changed."""

import numpy as np
import pytest

from banet_tf.deploy import depth_scale


def _tflite(scaling=True) -> bytes:
    """A small depth model ending as BANet does: logits, sigmoid, a multiplication by the maximum depth."""
    import keras
    import tensorflow as tf

    inputs = keras.Input((16, 24, 3), batch_size=1)
    x = keras.layers.Conv2D(1, 3, padding="same", kernel_initializer="glorot_uniform")(inputs / 255.0)
    if scaling:
        x = keras.layers.Rescaling(80.0)(keras.layers.Activation("sigmoid")(x))
    model = keras.Model(inputs, keras.layers.Reshape((16, 24, 1))(x))
    return tf.lite.TFLiteConverter.from_keras_model(model).convert()


def _ops(content):
    from banet_tf.runtime.litert import interpreter_of, op_details

    return [op["op_name"] for op in op_details(interpreter_of(model_content=content))]


@pytest.fixture(scope="module")
def model_and_images():
    rng = np.random.default_rng(3)
    return _tflite(), [rng.uniform(0, 255, (1, 16, 24, 3)).astype(np.float32) for _ in range(4)]


def test_scaling_multiplies_the_depth_and_changes_no_op(model_and_images):
    from banet_tf.deploy.scoring import predictions

    content, images = model_and_images
    assert depth_scale.scale_of(content) == pytest.approx(80.0)
    changed = depth_scale.scaled(content, 1.03)
    assert depth_scale.scale_of(changed) == pytest.approx(80.0 * 1.03, rel=1e-7)
    assert _ops(changed) == _ops(content)
    for before, after in zip(predictions(content, images), predictions(changed, images), strict=True):
        np.testing.assert_allclose(after, 1.03 * before, rtol=1e-6)
    with pytest.raises(ValueError, match="finite and > 0"):
        depth_scale.scaled(content, 0.0)


def test_the_correction_removes_a_scale_error_measured_against_the_reference(model_and_images):
    # The "quantized" model reads 2 % nearer than its reference everywhere: the correction finds the
    # factor that undoes it, and the corrected model's mean log error on those images is zero.
    from banet_tf.deploy.scoring import predictions

    content, images = model_and_images
    references = [1.02 * depth for depth in predictions(content, images)]
    corrected, report = depth_scale.correct_depth_scale(content, images, references)
    assert report["factor"] == pytest.approx(1.02, rel=1e-5)
    assert report["mean_log_error"]["before"] == pytest.approx(-np.log(1.02), rel=1e-4)
    assert abs(report["mean_log_error"]["after"]) < 1e-6 and report["images"] == 4
    for depth, reference in zip(predictions(corrected, images), references, strict=True):
        np.testing.assert_allclose(depth, reference, rtol=1e-5)
    assert "-1.96 %, now +0.000 %" in depth_scale.describe(report)


def test_the_scale_error_is_measured_on_the_pixels_with_ground_truth_only(model_and_images):
    # 2 % on the lower half (where a LiDAR has points), 10 % on the sky above: the mask decides.
    from banet_tf.deploy.scoring import predictions

    content, images = model_and_images
    depths = predictions(content, images)
    rows = np.arange(16)[:, None] >= 8
    references = [np.where(rows, 1.02, 1.10) * depth for depth in depths]
    masks = [np.broadcast_to(rows, depth.shape) for depth in depths]
    _, report = depth_scale.correct_depth_scale(content, images, references, masks)
    assert report["factor"] == pytest.approx(1.02, rel=1e-5) and report["pixels"] == 4 * 8 * 24
    _, everywhere = depth_scale.correct_depth_scale(content, images, references)
    assert everywhere["factor"] == pytest.approx(np.exp((np.log(1.02) + np.log(1.10)) / 2), rel=1e-5)
    assert everywhere["pixels"] == 4 * 16 * 24


def test_a_model_without_a_final_scaling_is_refused_by_what_it_lacks():
    with pytest.raises(ValueError, match="not a multiplication by a constant"):
        depth_scale.scaled(_tflite(scaling=False), 1.01)
    with pytest.raises(ValueError, match="no pixels"):
        depth_scale.mean_log_error([], [])
    with pytest.raises(ValueError, match="no pixels"):
        depth_scale.mean_log_error([np.ones((2, 2))], [np.ones((2, 2))], [np.zeros((2, 2), bool)])
