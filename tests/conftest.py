import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
import pytest

# Five stages of a 64x64 input at strides 2..32, with small, distinct channel counts.
TINY_INPUT = (64, 64)
TINY_STAGE_SHAPES = ((32, 32, 3), (16, 16, 4), (8, 8, 5), (4, 4, 6), (2, 2, 7))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_stages(rng, shapes=TINY_STAGE_SHAPES, batch=2):
    return [rng.normal(size=(batch, *shape)).astype("float32") for shape in shapes]


def random_images(rng, size=TINY_INPUT, batch=2):
    return rng.uniform(0, 255, size=(batch, *size, 3)).astype("float32")


@pytest.fixture(scope="session")
def kitti_root(tmp_path_factory):
    """A small KITTI-layout sample: 8 annotated samples (2 drives), written once per session."""
    from banet_tf.data.sample import write_kitti_sample

    root = tmp_path_factory.mktemp("kitti")
    counts = write_kitti_sample(str(root), count=8, seed=3)
    return root, counts


@pytest.fixture(scope="session")
def diode_root(tmp_path_factory):
    from banet_tf.data.sample import write_diode_sample

    root = tmp_path_factory.mktemp("diode")
    counts = write_diode_sample(str(root), count=4, seed=5)
    return root, counts


def copy_tree(source, destination):
    import shutil

    shutil.copytree(source, destination)
    return destination
