"""Five-stage feature extractors: images in, `[s1, ..., s5]` at strides 2-32 out.

BANet treats a classification network as a "visual sentence" of five stages
(paper Section III-A). Each backbone here is a `keras.Model` named
`"backbone"` whose five outputs are those stages, so a weights file of the
backbone alone can be loaded into it and the head never needs to know which
network produced the stages.
"""

from __future__ import annotations

import os
import re
import warnings

import keras

from banet_tf.config import BACKBONES
from banet_tf.errors import BanetError
from banet_tf.models.densenet import DENSENET161, densenet_stages
from banet_tf.models.registry import BACKBONE_SPECS, BackboneSpec

BACKBONE_NAME = "backbone"


class BackboneWeightsError(BanetError, RuntimeError):
    """Backbone weights could not be found, fetched or matched to the network."""


def _imagenet_application(spec: BackboneSpec, name: str, input_shape):
    try:
        return getattr(keras.applications, spec.application)(include_top=False, weights="imagenet",
                                                             input_shape=input_shape)
    except Exception as error:  # keras.utils.get_file raises a bare Exception on a failed fetch
        message = str(error)
        if "URL fetch failure" not in message:
            raise
        url = re.search(r"https?://\S+?(?=:? |$)", message)
        raise BackboneWeightsError(
            f"Could not fetch the ImageNet weights of backbone {name!r}: tried to download "
            f"{url.group(0) if url else 'its keras.applications weights file'} and failed ({message}). "
            "This machine looks offline. Download that file where there is network access and put it "
            "in Keras' cache folder ($KERAS_HOME/models, by default ~/.keras/models), or pass "
            "backbone_weights=None for random initialisation."
        ) from error


def build_backbone(name: str, input_size: tuple[int, int], weights: str | None = None) -> keras.Model:
    """Builds a five-stage backbone for normalised images of `input_size`.

    Args:
        name: One of `BACKBONES`.
        input_size: `(height, width)`, multiples of 32.
        weights: None (random init), `"imagenet"` (keras.applications weights,
            downloaded on first use) or the path to a `.weights.h5` file saved
            from a backbone of the same name and input size.

    Returns:
        A `keras.Model` named `"backbone"` with five outputs `s1..s5`.

    Raises:
        BackboneWeightsError: the weights cannot be fetched, found or loaded.
    """
    if name not in BACKBONE_SPECS:
        raise ValueError(f"Unknown backbone {name!r}. Valid backbones: {', '.join(BACKBONES)}.")
    spec = BACKBONE_SPECS[name]
    input_shape = (*input_size, 3)
    if weights == "imagenet" and spec.application is None:
        raise BackboneWeightsError(
            f"ImageNet weights for backbone {name!r} do not come from keras.applications, which has no "
            "DenseNet161. Convert torchvision's checkpoint once: python -m banet_tf.weights.convert_torchvision "
            "densenet161-8d451a50.pth --out weights/densenet161_imagenet.weights.h5, then pass "
            "backbone_weights='weights/densenet161_imagenet.weights.h5' (or None for random initialisation)."
        )

    if spec.application is None:
        images = keras.Input(input_shape, name="normalized_images")
        stages = densenet_stages(images, **DENSENET161)
    else:
        if weights == "imagenet":
            application = _imagenet_application(spec, name, input_shape)
        else:
            application = getattr(keras.applications, spec.application)(include_top=False, weights=None,
                                                                        input_shape=input_shape)
        images = application.input
        stages = [application.get_layer(layer).output for layer in spec.stage_layers]
    backbone = keras.Model(images, stages, name=BACKBONE_NAME)

    if weights not in (None, "imagenet"):
        load_backbone_weights(backbone, weights, name)
    return backbone


def load_backbone_weights(backbone: keras.Model, path: str, name: str) -> None:
    """Loads a `.weights.h5` file into `backbone`, naming the file on any failure."""
    if not os.path.isfile(path):
        raise BackboneWeightsError(
            f"Backbone weights file not found: {path!r} (backbone {name!r}). "
            "Expected a .weights.h5 file, or backbone_weights='imagenet' or None."
        )
    if not path.endswith(".weights.h5"):
        raise BackboneWeightsError(
            f"Backbone weights file {path!r} must end in '.weights.h5' (a Keras 3 weights file)."
        )
    # Keras only warns when parts of a file do not match and keeps the fresh
    # weights there; a backbone that is silently half-initialised is an error.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            backbone.load_weights(path)
        except Exception as error:
            raise BackboneWeightsError(
                f"Could not load backbone weights from {path!r} into backbone {name!r}: {error}"
            ) from error
    mismatches = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    if mismatches:
        raise BackboneWeightsError(
            f"Could not load backbone weights from {path!r} into backbone {name!r}: the file does not "
            f"match the network ({len(mismatches)} mismatch(es); first: {mismatches[0]})"
        )


def stage_channels(backbone: keras.Model) -> tuple[int, ...]:
    """The channel count of each of the five stages."""
    return tuple(int(s.shape[-1]) for s in backbone.outputs)
