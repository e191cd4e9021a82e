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
