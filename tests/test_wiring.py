"""The attention wiring of Eq. 1: which stages each attention map may see."""

import keras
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
    # The accessors are the backbone's outputs and the head's layers' outputs in the model's own graph.
    stages = keras.Model(model.input, model.stage_outputs)(images, training=False)
    expected = model.backbone(model.get_layer("preprocessing")(images), training=False)
    for stage, reference in zip(stages, expected, strict=True):
        np.testing.assert_array_equal(np.asarray(stage), np.asarray(reference))
    assert model.intermediate_outputs["attention"] is model.get_layer("attention").output
    assert list(model.intermediate_outputs) == ["features", "forward_attention", "attention_logits", "attention",
                                                "depth_logits"]


def test_head_rejects_stages_at_wrong_strides():
    with pytest.raises(ValueError, match=r"five stages at strides \(2, 4, 8, 16, 32\).*\(8, 8, 6\)"):
        build_banet_head("full", ((32, 32, 3), (16, 16, 4), (8, 8, 5), (8, 8, 6), (2, 2, 7)))
