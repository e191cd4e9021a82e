"""BANet (Bidirectional Attention Network) for monocular depth estimation.

The public API is imported lazily, so that the TensorFlow-free parts of the
package (the LiteRT runtime) can be used on a device without TensorFlow.
"""

from banet_tf import quiet

__version__ = "0.1.0"

# TensorFlow's C++ start-up lines are kept off the terminal (BANET_VERBOSE=1 shows them).
quiet.install()

_EXPORTS = {
    "BanetDepthEstimator": "banet_tf.models.estimator",
    "build_banet": "banet_tf.models.estimator",
    "build_banet_from_config": "banet_tf.models.estimator",
    "build_banet_head": "banet_tf.models.estimator",
    "expose_intermediates": "banet_tf.models.estimator",
    "load_model": "banet_tf.models.estimator",
    "save_model": "banet_tf.models.estimator",
    "build_backbone": "banet_tf.models.backbones",
    "BackboneWeightsError": "banet_tf.models.backbones",
    "ModelConfig": "banet_tf.config",
    "VARIANTS": "banet_tf.config",
    "BACKBONES": "banet_tf.config",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'banet_tf' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
