"""torchvision DenseNet161 checkpoint -> Keras backbone weights, checked against torch's own ops.

The checkpoint is written here with torchvision's real key names and shapes
and random values, so nothing is downloaded. The reference forward pass is
DenseNet161 written directly in `torch.nn.functional` from the same tensors.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

if os.environ.get("BANET_REQUIRE_TORCH") == "1":  # CI: the test must run
    import torch
else:
    torch = pytest.importorskip("torch", reason="the converter's test needs torch: BANET_WITH_TORCH=1 ./dev pytest "
                                                "(or pip install 'banet-tf[torch]')")
F = torch.nn.functional

from banet_tf import build_banet  # noqa: E402
from banet_tf.models.backbones import build_backbone  # noqa: E402
from banet_tf.weights.convert_torchvision import convert, main  # noqa: E402

GROWTH, STEM, BLOCKS, BOTTLENECK = 48, 96, (6, 12, 36, 24), 4
INPUT = (64, 96)


def _bn(state, prefix, channels, gen):
    state[f"{prefix}.weight"] = torch.rand(channels, generator=gen) + 0.5
    state[f"{prefix}.bias"] = torch.randn(channels, generator=gen) * 0.1
    state[f"{prefix}.running_mean"] = torch.randn(channels, generator=gen) * 0.1
    state[f"{prefix}.running_var"] = torch.rand(channels, generator=gen) + 0.5
    state[f"{prefix}.num_batches_tracked"] = torch.tensor(1000, dtype=torch.int64)


def _conv(state, key, out_channels, in_channels, k, gen):
    fan_in = in_channels * k * k
    state[key] = torch.randn(out_channels, in_channels, k, k, generator=gen) * (2.0 / fan_in) ** 0.5


def torchvision_state_dict(published_spelling=True, seed=0):
    """torchvision's densenet161() state_dict: its keys, shapes and dtypes, random values.

    `published_spelling` writes `denselayer1.norm.1.weight`, as the checkpoint
    file torchvision downloads does; otherwise `denselayer1.norm1.weight`.
    """
    gen = torch.Generator().manual_seed(seed)
    state = {}
    _conv(state, "features.conv0.weight", STEM, 3, 7, gen)
    _bn(state, "features.norm0", STEM, gen)
    channels = STEM
    sep = "." if published_spelling else ""
    for b, layers in enumerate(BLOCKS, start=1):
        for i in range(1, layers + 1):
            prefix = f"features.denseblock{b}.denselayer{i}"
            width = channels + (i - 1) * GROWTH
            _bn(state, f"{prefix}.norm{sep}1", width, gen)
            _conv(state, f"{prefix}.conv{sep}1.weight", BOTTLENECK * GROWTH, width, 1, gen)
            _bn(state, f"{prefix}.norm{sep}2", BOTTLENECK * GROWTH, gen)
            _conv(state, f"{prefix}.conv{sep}2.weight", GROWTH, BOTTLENECK * GROWTH, 3, gen)
        channels += layers * GROWTH
        if b < len(BLOCKS):
            _bn(state, f"features.transition{b}.norm", channels, gen)
            _conv(state, f"features.transition{b}.conv.weight", channels // 2, channels, 1, gen)
            channels //= 2
    _bn(state, "features.norm5", channels, gen)
    state["classifier.weight"] = torch.randn(1000, channels, generator=gen) * 0.01
    state["classifier.bias"] = torch.zeros(1000)
    return state


def reference_stages(state, images):
    """DenseNet161's five stages from torch.nn.functional alone, NCHW in and out."""
    state = {k.replace("norm.", "norm").replace("conv.", "conv") if "denselayer" in k else k: v
             for k, v in state.items()}

    def bn(x, prefix):
        return F.batch_norm(x, state[f"{prefix}.running_mean"], state[f"{prefix}.running_var"],
                            state[f"{prefix}.weight"], state[f"{prefix}.bias"], training=False, eps=1e-5)

    x = F.conv2d(images, state["features.conv0.weight"], stride=2, padding=3)
    s1 = F.relu(bn(x, "features.norm0"))
    x = F.max_pool2d(s1, 3, stride=2, padding=1)
    stages = [s1]
    for b, layers in enumerate(BLOCKS, start=1):
        for i in range(1, layers + 1):
            p = f"features.denseblock{b}.denselayer{i}"
            y = F.conv2d(F.relu(bn(x, f"{p}.norm1")), state[f"{p}.conv1.weight"])
            y = F.conv2d(F.relu(bn(y, f"{p}.norm2")), state[f"{p}.conv2.weight"], padding=1)
            x = torch.cat([x, y], dim=1)
        if b < len(BLOCKS):
            stages.append(x)
            p = f"features.transition{b}"
            x = F.avg_pool2d(F.conv2d(F.relu(bn(x, f"{p}.norm")), state[f"{p}.conv.weight"]), 2, stride=2)
    stages.append(F.relu(bn(x, "features.norm5")))
    return stages


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    folder = tmp_path_factory.mktemp("torchvision")
    state = torchvision_state_dict(published_spelling=True)
    checkpoint = str(folder / "densenet161.pth")
    torch.save(state, checkpoint)
    out = str(folder / "densenet161_imagenet.weights.h5")
    convert(checkpoint, out, log=lambda *_: None)
    return state, out


@pytest.mark.slow
def test_converted_backbone_matches_torch_functional_stages(converted):
    state, out = converted
    images = np.random.default_rng(0).normal(size=(2, *INPUT, 3)).astype("float32")
    with torch.no_grad():
        expected = [s.numpy().transpose(0, 2, 3, 1) for s in reference_stages(state, torch.from_numpy(
            images.transpose(0, 3, 1, 2).copy()))]
    # The converted file loads into the backbone inside a full BANet model, at another input size.
    model = build_banet("full", backbone="densenet161", input_size=INPUT, backbone_weights=out)
    stages = model.get_layer("backbone")(images)
    assert len(stages) == 5
    for i, (got, want) in enumerate(zip(stages, expected, strict=True), start=1):
        got = np.asarray(got)
        assert got.shape == want.shape, f"s{i}"
        scale = max(1.0, float(np.abs(want).max()))
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * scale, err_msg=f"stage s{i}")
    # BN statistics and epsilon are torchvision's.
    norm5 = model.get_layer("backbone").get_layer("norm5")
    np.testing.assert_array_equal(norm5.moving_variance.numpy(), state["features.norm5.running_var"].numpy())
    assert norm5.epsilon == 1e-5


def test_both_key_spellings_convert_to_the_same_weights(tmp_path, converted):
    _, published = converted
    checkpoint = str(tmp_path / "current.pth")
    torch.save(torchvision_state_dict(published_spelling=False), checkpoint)
    out = str(tmp_path / "current.weights.h5")
    assert main([checkpoint, "--out", out]) == 0
    a, b = build_backbone("densenet161", INPUT, published), build_backbone("densenet161", INPUT, out)
    for x, y in zip(a.weights, b.weights, strict=True):
        np.testing.assert_array_equal(x.numpy(), y.numpy())


def _refused(tmp_path, state, capsys):
    checkpoint = str(tmp_path / "bad.pth")
    torch.save(state, checkpoint)
    out = tmp_path / "bad.weights.h5"
    assert main([checkpoint, "--out", str(out)]) == 1
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.endswith(".h5")]
    return capsys.readouterr().err


def test_mismatched_checkpoints_are_refused_naming_the_first_mismatch(tmp_path, capsys):
    state = torchvision_state_dict()
    del state["features.denseblock2.denselayer3.norm.2.running_var"]
    assert "'features.denseblock2.denselayer3.norm2.running_var'" in _refused(tmp_path, state, capsys)

    state = torchvision_state_dict()
    state["features.transition1.conv.weight"] = torch.zeros(192, 384, 3, 3)
    err = _refused(tmp_path, state, capsys)
    assert "'features.transition1.conv.weight' has shape (192, 384, 3, 3)" in err and "(1, 1, 384, 192)" in err

    state = torchvision_state_dict()
    state["features.denseblock4.denselayer25.conv.1.weight"] = torch.zeros(192, 2208, 1, 1)
    assert "'features.denseblock4.denselayer25.conv1.weight' has no place" in _refused(tmp_path, state, capsys)

    torch.save([1, 2, 3], str(tmp_path / "list.pth"))
    assert main([str(tmp_path / "list.pth"), "--out", str(tmp_path / "x.weights.h5")]) == 1
    assert "expected a state_dict" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.pth"), "--out", str(tmp_path / "x.weights.h5")]) == 1
    err = capsys.readouterr().err
    assert "checkpoint not found" in err and "missing.pth" in err


def test_the_rest_of_the_project_never_imports_torch():
    code = ("import sys, banet_tf, banet_tf.models.estimator, banet_tf.training.trainer, banet_tf.deploy.export, "
            "banet_tf.runtime.infer, banet_tf.visualize; "
            "sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
