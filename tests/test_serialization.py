import json
import warnings
import zipfile

import keras
import numpy as np
import pytest
from conftest import random_images

from banet_tf import (
    VARIANTS,
    BanetDepthEstimator,
    ModelConfig,
    build_banet,
    build_banet_from_config,
    expose_intermediates,
    load_model,
)
from banet_tf.errors import ConfigError, ModelFileError
from banet_tf.layers import (
    AttentionFusion,
    DepthToSpace,
    DirectionalAttention,
    ImagePreprocessing,
    MapBatchNormalization,
    MapSoftmax,
    MapwiseConvolution,
)


@pytest.mark.parametrize(
    "layer",
    [ImagePreprocessing(mode="caffe", name="pre"), DepthToSpace(4, name="d2s"), AttentionFusion(name="fusion"),
     DirectionalAttention("backward", markov=True, kernel_size=5, name="attention"),
     MapwiseConvolution(7, name="context"), MapSoftmax(name="softmax"),
     MapBatchNormalization(momentum=0.9, name="bn")],
    ids=lambda layer: type(layer).__name__,
)
def test_layer_config_round_trip(layer):
    config = layer.get_config()
    clone = type(layer).from_config(config)
    assert clone.get_config() == config
    restored = keras.saving.deserialize_keras_object(keras.saving.serialize_keras_object(layer))
    assert type(restored) is type(layer) and restored.get_config() == config


def test_layers_compute_what_they_say(rng):
    x = rng.uniform(0, 255, size=(1, 4, 4, 3)).astype("float32")
    np.testing.assert_allclose(ImagePreprocessing("tf")(x), x / 127.5 - 1, rtol=1e-6)
    np.testing.assert_allclose(
        ImagePreprocessing("torch")(x), (x / 255 - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225], rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(ImagePreprocessing("caffe")(x), x[..., ::-1] - [103.939, 116.779, 123.68], atol=1e-4)
    # DCR order: channel c of pixel (y, x) goes to (y * b + c // b, x * b + c % b).
    y = np.arange(16, dtype="float32").reshape(1, 1, 1, 16)
    np.testing.assert_array_equal(np.asarray(DepthToSpace(4)(y))[0, :, :, 0], np.arange(16).reshape(4, 4))
    with pytest.raises(ValueError, match="mode 'bgr'"):
        ImagePreprocessing("bgr")
    with pytest.raises(ValueError, match="channels divisible by 16"):
        DepthToSpace(4)(keras.Input((2, 2, 8)))


@pytest.mark.parametrize("variant", VARIANTS)
def test_keras_round_trip_reproduces_outputs(variant, tmp_path, rng):
    model = build_banet(variant, backbone="mobilenet_v2", input_size=(64, 96), max_depth=50.0)
    # Non-trivial BN statistics, so that a weight that failed to load would show.
    _perturb_batchnorm_statistics(model, rng)
    images = random_images(rng, size=(64, 96))
    expected = np.asarray(model(images, training=False))
    path = str(tmp_path / f"{variant}.keras")
    model.save(path)
    with zipfile.ZipFile(path) as archive:
        config = json.loads(archive.read("config.json"))
    assert "Lambda" not in json.dumps(config)
    # Safe mode, no custom_objects: the project's layers are registered.
    restored = keras.saving.load_model(path, safe_mode=True)
    np.testing.assert_allclose(np.asarray(restored(images, training=False)), expected, atol=1e-6, rtol=1e-6)
    # The file holds the model's description, and the rebuilt model knows it.
    assert config["class_name"] == "BanetDepthEstimator"
    assert config["config"] == {"name": model.name, "trainable": True, "variant": variant,
                                "backbone": "mobilenet_v2", "input_size": [64, 96], "max_depth_m": 50.0,
                                "precision": "float32"}
    assert isinstance(restored, BanetDepthEstimator)
    assert (restored.variant, restored.backbone_name, restored.input_size, restored.max_depth_m) == (
        variant, "mobilenet_v2", (64, 96), 50.0)
    assert load_model(path).name == model.name


def _perturb_batchnorm_statistics(model, rng):
    for variable in model.non_trainable_weights:
        if "moving_variance" in variable.path:
            variable.assign(rng.uniform(0.5, 2.0, size=variable.shape).astype("float32"))


@pytest.mark.parametrize("variant", ["full", "vanilla"])
def test_a_file_of_the_earlier_functional_model_loads_and_predicts_the_same(variant, tmp_path, rng):
    # Before BanetDepthEstimator, build_banet returned keras.Model(images, depth, name="banet_<variant>_<backbone>")
    # and .keras files held that plain functional graph.
    model = build_banet(variant, backbone="mobilenet_v2", input_size=(64, 96), max_depth=50.0)
    _perturb_batchnorm_statistics(model, rng)
    earlier = keras.Model(model.input, model.output, name=model.name)
    path = str(tmp_path / "earlier.keras")
    earlier.save(path)
    with zipfile.ZipFile(path) as archive:
        assert json.loads(archive.read("config.json"))["class_name"] == "Functional"
    images = random_images(rng, size=(64, 96))
    loaded = load_model(path)
    assert isinstance(loaded, BanetDepthEstimator)
    assert (loaded.variant, loaded.input_size, loaded.max_depth_m) == (variant, (64, 96), 50.0)
    np.testing.assert_array_equal(np.asarray(loaded(images, training=False)),
                                  np.asarray(model(images, training=False)))
    assert sorted(expose_intermediates(loaded).output) == sorted(expose_intermediates(model).output)


def test_a_file_saved_before_the_heads_litert_forms_loads_and_predicts_the_same(tmp_path, rng):
    # Such a file holds a BanetDepthEstimator's config, and weights that Keras stored by the layer classes and
    # order of the head it had then: stock BNs, convolutions, pooling and upsampling (`head.stock_layers`).
    from banet_tf.models.head import stock_layers

    with stock_layers():
        earlier = build_banet("full", backbone="mobilenet_v2", input_size=(64, 96), max_depth=50.0)
    assert type(earlier.get_layer("attention_logits")) is keras.layers.Conv2D
    _perturb_batchnorm_statistics(earlier, rng)
    path = str(tmp_path / "earlier.keras")
    earlier.save(path)
    with pytest.raises(ValueError, match="could not be loaded"), warnings.catch_warnings():  # not today's layout
        warnings.simplefilter("ignore")  # Keras' notes on each part it skips
        keras.saving.load_model(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing about the parts the first attempt skipped
        loaded = load_model(path)
    assert type(loaded.get_layer("attention_logits")).__name__ == "BlockConvolution"
    images = random_images(rng, size=(64, 96))
    np.testing.assert_allclose(np.asarray(loaded(images, training=False)),
                               np.asarray(earlier(images, training=False)), rtol=1e-5, atol=1e-4)


def test_a_file_of_another_model_is_refused_with_its_path(tmp_path):
    inputs = keras.Input((8, 8, 3))
    path = str(tmp_path / "other.keras")
    keras.Model(inputs, keras.layers.Conv2D(1, 1)(inputs), name="segmenter").save(path)
    with pytest.raises(ModelFileError, match=r"other\.keras: model 'segmenter' is not a BANet model"):
        load_model(path)
    with pytest.raises(ModelFileError, match="not a BanetDepthEstimator"):
        expose_intermediates(keras.saving.load_model(path))


@pytest.mark.parametrize(
    "loader",
    ["import banet_tf; m = banet_tf.load_model(path)",
     "import keras, banet_tf.models.estimator; m = keras.saving.load_model(path)"],
    ids=["banet_tf.load_model", "keras.saving.load_model"],
)
def test_fresh_process_loads_without_custom_objects(loader, tmp_path):
    import subprocess
    import sys

    path = str(tmp_path / "model.keras")
    build_banet("markov", backbone="mobilenet_v2", input_size=(64, 64)).save(path)
    code = f"path = {path!r}; {loader}; print(m.name, m.output.shape)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "banet_markov_mobilenet_v2 (None, 64, 64, 1)" in result.stdout


def test_a_mixed_precision_model_keeps_its_precision_through_a_file(tmp_path, rng):
    model = build_banet_from_config(ModelConfig("forward", "mobilenet_v2", (64, 64)), precision="mixed_float16")
    assert keras.mixed_precision.global_policy().name == "float32"  # the process's policy is left alone
    assert model.backbone.dtype_policy.name == "mixed_float16"
    assert model.output.dtype == "float32"  # depth stays float32
    path = str(tmp_path / "mixed.keras")
    model.save(path)
    restored = load_model(path)
    assert restored.precision == "mixed_float16" and restored.get_layer("attention").compute_dtype == "float16"
    images = random_images(rng, size=(64, 64))
    np.testing.assert_array_equal(np.asarray(restored(images, training=False)),
                                  np.asarray(model(images, training=False)))
    # Without a precision, the model follows Keras' global policy, as Keras layers do.
    keras.mixed_precision.set_global_policy("mixed_bfloat16")
    try:
        assert BanetDepthEstimator(backbone="mobilenet_v2", input_size=(64, 64)).precision == "mixed_bfloat16"
    finally:
        keras.mixed_precision.set_global_policy("float32")
    with pytest.raises(ConfigError, match="Unknown precision 'float8'"):
        BanetDepthEstimator(backbone="mobilenet_v2", input_size=(64, 64), precision="float8")


@pytest.mark.parametrize("variant", ["markov", "local"])
def test_markov_and_local_run_and_learn_in_mixed_float16(variant, rng):
    """The two variants whose attention is built differently (the Markov chain, the local windows): in
    float16 they compute the float32 model's depth, and their loss-scaled gradients are finite and close."""
    import tensorflow as tf

    config = ModelConfig(variant, "mobilenet_v2", (64, 96))
    full = build_banet_from_config(config)
    half = build_banet_from_config(config, precision="mixed_float16")
    weights = [w + rng.normal(0, 0.05, w.shape).astype(w.dtype) for w in full.get_weights()]  # not the init
    full.set_weights(weights)
    half.set_weights(weights)
    assert half.get_layer("attention").compute_dtype == "float16" and half.output.dtype == "float32"
    images = random_images(rng, size=(64, 96))
    target = tf.constant(rng.uniform(5, 40, (2, 64, 96, 1)).astype("float32"))
    expected = np.asarray(full(images, training=False))
    got = np.asarray(half(images, training=False))
    assert np.isfinite(got).all() and np.median(np.abs(got - expected) / expected) < 0.01
    gradients, scale = {}, 2.0**12  # a loss scale, as LossScaleOptimizer applies: float16 gradients stay normal
    for name, model in (("float32", full), ("mixed_float16", half)):
        with tf.GradientTape() as tape:
            loss = tf.reduce_mean(tf.abs(model(images, training=False) - target))
            scaled = loss * scale if name == "mixed_float16" else loss
        grads = tape.gradient(scaled, model.trainable_weights)
        if name == "mixed_float16":
            grads = [tf.cast(g, tf.float32) / scale for g in grads]
        gradients[name] = np.concatenate([np.ravel(np.asarray(g, np.float32)) for g in grads])
    assert np.isfinite(gradients["mixed_float16"]).all()
    cosine = np.dot(gradients["float32"], gradients["mixed_float16"]) / (
        np.linalg.norm(gradients["float32"]) * np.linalg.norm(gradients["mixed_float16"]))
    assert cosine > 0.99, cosine
