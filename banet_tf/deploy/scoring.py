"""A `.tflite` file's depth on images under LiteRT, and how far it is from a reference depth: the measure that
the float-layer selection, the integer-only selection and the depth scale correction share."""

from __future__ import annotations

import os
import tempfile

import numpy as np

from banet_tf.runtime.litert import DepthModel


def predictions(content: bytes, images, kernels: str = "xnnpack") -> list[np.ndarray]:
    """The depth of a `.tflite` under LiteRT for each of `images` ((1, H, W, 3) float32 in [0, 255]), on
    `kernels` (`litert.KERNELS`)."""
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "model.tflite")
        with open(path, "wb") as f:
            f.write(content)
        model = DepthModel(path, kernels=kernels)
        return [model.predict(image[0]) for image in images]


def relative_difference(depths, references) -> float:
    """The median over all pixels of |depth - reference| / reference."""
    ratios = [np.abs(d - r) / np.maximum(r, 1e-6) for d, r in zip(depths, references, strict=True)]
    return float(np.median(np.concatenate([ratio.ravel() for ratio in ratios])))
