"""Every paper config in `configs/` loads, builds, and has its table row's parameter count.

With DenseNet161 the trainable parameters equal the paper's tables (DESIGN.md
section 1): 26,472,000 in the backbone plus the head of the variant, whose
global-context FC grows with the input size (so KITTI's and DIODE's rows differ).
"""

import functools
import glob
import os

import keras
import pytest

from banet_tf.config import VARIANTS, ModelConfig
from banet_tf.models.backbones import build_backbone
from banet_tf.models.estimator import build_banet_from_config, build_banet_head
from banet_tf.paper import TABLES
from banet_tf.summary import summarize
from banet_tf.training import options

# One work unit of the parallel suite (tests/conftest.py): the backbones built once below serve every test.
pytestmark = pytest.mark.xdist_group("parameter_counts")

CONFIGS = os.path.join(os.path.dirname(__file__), "..", "configs")
CASES = [(key, variant) for key in TABLES for variant in VARIANTS]


def test_there_is_one_config_per_paper_row():
    files = sorted(os.path.basename(p) for p in glob.glob(os.path.join(CONFIGS, "*.yaml")))
    assert files == sorted(f"{key}_{variant}.yaml" for key, variant in CASES)


@pytest.mark.slow
@pytest.mark.parametrize("key, variant", CASES, ids=[f"{k}_{v}" for k, v in CASES])
def test_paper_config_builds_with_the_papers_parameter_count(key, variant):
    table, path = TABLES[key], os.path.join(CONFIGS, f"{key}_{variant}.yaml")
    data, model_config, train, sample = options.resolve(["--config", path, "--data-root", "/data/root"])
    assert not sample
    # The recipe of the paper's Section IV for this table.
    assert (data.dataset, model_config.variant, model_config.backbone) == (table.dataset, variant, "densenet161")
    assert model_config.input_size == table.input_size and data.input_size == table.input_size
    assert data.max_depth_m == model_config.max_depth_m == table.max_depth_m
    assert data.downsample == 2 and data.flip
    assert data.crop_size == ((352, 1216) if table.dataset == "kitti" else None)
    if table.dataset == "diode":
        assert data.scene_type == table.scene_type
    assert (train.epochs, train.batch_size, train.learning_rate, train.min_learning_rate) == (50, 32, 1e-4, 1e-5)
    assert (train.plateau_patience, train.plateau_factor, train.weight_decay) == (10, 0.1, 0.0)
    assert train.loss == ("silog" if table.dataset == "kitti" else "l1")
    assert train.val_split == table.split and train.name == f"{key}_{variant}"
    assert model_config.backbone_weights == "weights/densenet161_imagenet.weights.h5"

    # Built as configured, but from random weights: the converted ImageNet file is not in the repository.
    # The backbone is built once per input size; each variant's head from the backbone's stage shapes.
    backbone, stages = _backbone(model_config.input_size)
    trainable = backbone + _head_count(variant, stages)
    # The construction reproduces the table to its two decimals.
    assert round(trainable / 1e6, 2) == table.rows[variant]["params_m"]
    # torchvision's DenseNet161 without its classifier: 26,472,000 parameters.
    assert backbone == 26_472_000


@pytest.mark.slow
@pytest.mark.parametrize("input_size", sorted({table.input_size for table in TABLES.values()}))
def test_a_whole_model_counts_its_backbone_and_head(input_size):
    """One whole BANet-Full per paper input size: `summarize` counts what its weights hold, and that is the
    backbone's count plus the head's alone, as the per-variant rows above add them."""
    keras.backend.clear_session()
    model = build_banet_from_config(ModelConfig("full", "densenet161", input_size, max_depth_m=1.0))
    summary = summarize(model)
    trainable = summary["parameters"]["trainable"]
    assert trainable == sum(int(w.numpy().size) for w in model.trainable_weights)
    backbone, stages = _backbone(input_size)
    assert summary["parameters"]["by_part"]["backbone"]["trainable"] == backbone
    assert stages == tuple(tuple(int(d) for d in output.shape[1:]) for output in model.backbone.outputs)
    assert trainable == backbone + _head_count("full", stages)


@functools.cache
def _backbone(input_size):
    """`(trainable parameters, the five stage shapes)` of DenseNet161 at `input_size`, built once per size."""
    keras.backend.clear_session()
    backbone = build_backbone("densenet161", input_size)
    count = sum(int(w.numpy().size) for w in backbone.trainable_weights)
    return count, tuple(tuple(int(d) for d in output.shape[1:]) for output in backbone.outputs)


@functools.cache
def _head_count(variant, stages):
    """The trainable parameters of a variant's head alone on those stages."""
    return sum(int(w.numpy().size) for w in build_banet_head(variant, stages).trainable_weights)


def test_a_config_without_a_data_root_is_refused(capsys):
    with pytest.raises(SystemExit):
        options.resolve(["--config", os.path.join(CONFIGS, "kitti_full.yaml")])
    err = capsys.readouterr().err
    assert "kitti_full.yaml" in err and "--data-root" in err
