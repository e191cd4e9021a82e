"""The depth-estimation task: images in [0, 255] to depth in metres.

`BanetDepthEstimator` is the model: a functional Keras model that knows its
variant, backbone, input size and depth range, saves them in its config, and
hands out its backbone stages and the head's intermediate maps.

The task owns what turns the head's logits into a prediction: the sigmoid of
Eq. 3 and the scaling by `max_depth_m`. The backbone and head stay free of
both, so a change of dataset range never touches them.
"""

from __future__ import annotations

import contextlib
import json
import re
import warnings
import zipfile

import keras

from banet_tf import fileio
from banet_tf.config import MIXED_PRECISION, ModelConfig
from banet_tf.errors import ConfigError, ModelFileError
from banet_tf.layers import PACKAGE, ImagePreprocessing
from banet_tf.models import names
from banet_tf.models.backbones import BACKBONE_NAME, build_backbone
from banet_tf.models.head import INTERMEDIATE_NAMES, banet_head, stock_layers
from banet_tf.models.registry import BACKBONE_SPECS

INPUT_NAME, OUTPUT_NAME = names.INPUT, names.OUTPUT
# Layers whose ops stay float in an int8 model (post-training and QAT alike): Eq. 2's softmax,
# Eq. 3's sum_i A_i * f_i (from int8 logits and features), the sigmoid and the scaling to metres.
# In int8 the depth would have 256 levels. `head.INT8_FLOAT_CANDIDATES` lists what may stay float too.
INT8_FLOAT_LAYERS = names.INT8_FLOAT_LAYERS


@contextlib.contextmanager
def _global_policy(name: str):
    """Builds layers under the dtype policy `name`; the process's policy is restored after."""
    previous = keras.mixed_precision.global_policy()
    keras.mixed_precision.set_global_policy(name)
    try:
        yield
    finally:
        keras.mixed_precision.set_global_policy(previous)


@keras.saving.register_keras_serializable(package=PACKAGE)
class BanetDepthEstimator(keras.Model):
    """BANet: float32 RGB in [0, 255], (B, H, W, 3), to depth in metres, (B, H, W, 1).

    A functional model: ImagePreprocessing, the backbone (one layer named
    `backbone` with the five stages as outputs), the head of the variant
    (`banet_tf.models.head.banet_head`), Eq. 3's sigmoid and the scaling to
    metres. Its config is the arguments below, so a `.keras` file rebuilds
    it by calling this constructor and then loads the weights.

    Args:
        variant: One of `VARIANTS` (paper Section III-A).
        backbone: One of `BACKBONES`.
        input_size: `(height, width)`, multiples of 32.
        max_depth_m: Depth in metres of a sigmoid output of 1.
        backbone_weights: None (random), `"imagenet"` or a backbone
            `.weights.h5` path; used when built, not saved (the weights are
            in the model's own file).
        precision: The dtype policy the layers compute in: `"float32"`,
            `"mixed_float16"` or `"mixed_bfloat16"`; None for Keras' global
            policy (`keras.mixed_precision.set_global_policy`). The depth
            output stays float32 under a mixed policy (float16 steps are
            3 cm at 60 m).
        **kwargs: `name` and `trainable`, as for any Keras model.

    Raises:
        ConfigError: a bad variant, backbone, input size, max depth or
            precision, naming the value and the valid choices.
    """

    def __init__(self, variant="full", backbone="densenet161", input_size=(192, 608), max_depth_m=80.0,
                 backbone_weights=None, precision=None, **kwargs):
        config = ModelConfig(variant=variant, backbone=backbone, input_size=input_size,
                             max_depth_m=max_depth_m, backbone_weights=backbone_weights)
        precision = precision or keras.mixed_precision.global_policy().name
        if precision not in MIXED_PRECISION:
            raise ConfigError(f"Unknown precision {precision!r}. Valid precisions: {', '.join(MIXED_PRECISION)}.")
        with _global_policy(precision):
            images = keras.Input((*config.input_size, 3), name=INPUT_NAME)
            x = ImagePreprocessing(BACKBONE_SPECS[config.backbone].preprocessing, name=names.PREPROCESSING)(images)
            stages = build_backbone(config.backbone, config.input_size, config.backbone_weights)(x)
            head = banet_head(stages, config.variant)
            depth = keras.layers.Activation("sigmoid", name=names.DEPTH_NORMALIZED, dtype="float32")(
                head["depth_logits"])
            depth = keras.layers.Rescaling(config.max_depth_m, name=OUTPUT_NAME, dtype="float32")(depth)
        kwargs.setdefault("name", f"banet_{config.variant}_{config.backbone}")
        super().__init__(inputs=images, outputs=depth, **kwargs)
        # Plain attributes after the functional init, as Keras tracks them only from there.
        self.model_config = config
        self.precision = precision
        self._stage_outputs = tuple(stages)
        self._head_outputs = tuple(head.items())

    @property
    def variant(self) -> str:
        return self.model_config.variant

    @property
    def backbone_name(self) -> str:
        return self.model_config.backbone

    @property
    def input_size(self) -> tuple[int, int]:
        return self.model_config.input_size

    @property
    def max_depth_m(self) -> float:
        return self.model_config.max_depth_m

    @property
    def backbone(self) -> keras.Model:
        """The backbone, a model from the preprocessed image to `[s1..s5]`."""
        return self.get_layer(BACKBONE_NAME)

    @property
    def stage_outputs(self) -> list:
        """The five backbone stages `s1..s5` (strides 2-32) as symbolic tensors of this model's graph."""
        return list(self._stage_outputs)

    @property
    def intermediate_outputs(self) -> dict:
        """The head's intermediate maps this variant has, by their `head.INTERMEDIATE_NAMES` names.

        Symbolic tensors of this model's graph: `"attention"` is A, the
        per-pixel stage weights that sum to 1; vanilla has only
        `"depth_logits"`.
        """
        head = dict(self._head_outputs)
        return {name: head[name] for name in INTERMEDIATE_NAMES if name in head}

    def get_config(self) -> dict:
        return {
            "name": self.name,
            "trainable": self.trainable,
            "variant": self.variant,
            "backbone": self.backbone_name,
            "input_size": list(self.input_size),
            "max_depth_m": self.max_depth_m,
            "precision": self.precision,
        }

    @classmethod
    def from_config(cls, config: dict) -> BanetDepthEstimator:
        return cls(**config)


def build_banet(
    variant: str = "full",
    backbone: str = "densenet161",
    input_size: tuple[int, int] = (192, 608),
    max_depth: float = 80.0,
    backbone_weights: str | None = None,
    outputs: str = "depth",
) -> keras.Model:
    """Builds a BANet depth estimator.

    Args:
        variant: `"full"`, `"vanilla"`, `"forward"`, `"backward"`, `"markov"`
            or `"local"` (paper Section III-A).
        backbone: `"densenet161"` (the paper's), `"densenet121"`,
            `"densenet169"`, `"densenet201"`, `"resnet50"` or `"mobilenet_v2"`.
        input_size: `(height, width)`, both multiples of 32. The paper uses
            (192, 608) on KITTI and (384, 512) on DIODE.
        max_depth: Depth in metres of a sigmoid output of 1 (80 on KITTI).
        backbone_weights: None (random), `"imagenet"` or a backbone
            `.weights.h5` path.
        outputs: `"depth"` for the deployable model, or `"all"` for a model
            whose outputs are a dict of `"depth"`, `"stages"` and every
            intermediate map of `expose_intermediates`.

    Returns:
        A `keras.Model` taking float32 RGB in [0, 255], (B, H, W, 3), and
        returning depth in metres, (B, H, W, 1) (or the dict above).

    Raises:
        ValueError: a bad variant, backbone, input size or max depth, naming
            the value and the valid choices.
    """
    if outputs not in ("depth", "all"):
        raise ValueError(f"outputs must be 'depth' or 'all'. Received: outputs={outputs!r}")
    model = BanetDepthEstimator(variant, backbone, input_size, max_depth, backbone_weights)
    return expose_intermediates(model) if outputs == "all" else model


def build_banet_from_config(config: ModelConfig, precision: str | None = None) -> BanetDepthEstimator:
    """Builds the depth estimator that a `ModelConfig` describes (layers computing in `precision`, see
    `BanetDepthEstimator`)."""
    return BanetDepthEstimator(config.variant, config.backbone, config.input_size, config.max_depth_m,
                               config.backbone_weights, precision=precision)


def build_banet_head(variant: str, stage_shapes) -> keras.Model:
    """The head alone, with the five stages as inputs (for tests and analysis).

    Args:
        variant: One of the six variants.
        stage_shapes: Five `(h, w, channels)` tuples at strides 2-32.

    Returns:
        A `keras.Model` from `[s1..s5]` to the dict of `banet_head`.
    """
    stages = [keras.Input(shape, name=f"s{i}") for i, shape in enumerate(stage_shapes, start=1)]
    return keras.Model(stages, banet_head(stages, variant), name=f"banet_{variant}_head")


def expose_intermediates(model: BanetDepthEstimator) -> keras.Model:
    """A model that shares `model`'s weights and returns its intermediate maps.

    Returns:
        A `keras.Model` whose output is a dict: `"depth"` (metres),
        `"stages"` (the five backbone stages, `model.stage_outputs`), and
        the head's maps of `model.intermediate_outputs`.
    """
    if not isinstance(model, BanetDepthEstimator):
        raise ModelFileError(f"{model.name!r} is a {type(model).__name__}, not a BanetDepthEstimator: "
                             "build it with build_banet or load it with banet_tf.load_model")
    outputs = {"depth": model.output, "stages": model.stage_outputs, **model.intermediate_outputs}
    return keras.Model(model.input, outputs, name=f"{model.name}_intermediates")


# The name `BanetDepthEstimator` gives a model, and gave the plain functional models of earlier files.
_MODEL_NAME = re.compile(r"banet_(?P<variant>[a-z]+)_(?P<backbone>[a-z0-9_]+)")


def save_model(model: keras.Model, path: str) -> None:
    """Saves `model` as a `.keras` file, atomically, and the same weights as the same bytes.

    Keras stamps each archive with the entries' modification times and `metadata.json`'s `date_saved`
    (which its loader never reads); both are left out, so that a reproducible run's best model is too.
    """
    with fileio.atomic_path(path) as tmp:
        model.save(tmp)
        with zipfile.ZipFile(tmp) as source:
            entries = [(info, source.read(info)) for info in source.infolist()]
        with zipfile.ZipFile(tmp, "w") as target:
            for info, data in entries:
                if info.filename == "metadata.json":
                    data = json.dumps({k: v for k, v in json.loads(data).items() if k != "date_saved"}).encode()
                fixed = zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0))
                fixed.compress_type, fixed.external_attr = info.compress_type, info.external_attr
                target.writestr(fixed, data)


def load_model(path: str) -> BanetDepthEstimator:
    """Loads a `.keras` BANet model in Keras' safe mode (no code in the file runs).

    A file from before `BanetDepthEstimator` holds a plain functional model
    named `banet_<variant>_<backbone>`; it is rebuilt as one, with its
    weights, and predicts the same.

    Raises:
        ModelFileError: the file does not hold a BANet model.
    """
    # A file of the earlier layout fails to load after Keras warned about each part it skipped; those
    # warnings are shown only if this load stands.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = keras.saving.load_model(path, safe_mode=True)
        except ValueError as error:
            if "could not be loaded" not in str(error):
                raise
            model = None
    if model is None:
        return _load_stock_layers(path)
    for warning in caught:
        warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    if isinstance(model, BanetDepthEstimator):
        return model
    return _upgrade_functional(model, path)


def _copy_weights(source: keras.Model, target: BanetDepthEstimator, path: str) -> BanetDepthEstimator:
    """Copies every layer's weights from `source` to the layer of the same name in `target` (shapes checked)."""
    layers = {layer.name: layer for layer in source.layers}
    for layer in target.layers:
        if not layer.weights:
            continue
        twin = layers.get(layer.name)
        shapes = [tuple(w.shape) for w in layer.weights]
        if twin is None or [tuple(w.shape) for w in twin.weights] != shapes:
            raise ModelFileError(f"{path}: the weights of {source.name!r} do not match a rebuilt "
                                 f"{target.variant} {target.backbone_name} model (layer {layer.name!r})")
        layer.set_weights(twin.get_weights())
    return target


def _load_stock_layers(path: str) -> BanetDepthEstimator:
    """A `BanetDepthEstimator` file saved before the head's LiteRT forms: its weights are stored by the layout
    of the stock layers it had (`head.stock_layers`), so they are loaded into that build and copied over."""
    with zipfile.ZipFile(path) as archive:
        config = json.loads(archive.read("config.json"))["config"]
    with stock_layers():
        stock = BanetDepthEstimator.from_config(config)
    stock.load_weights(path)
    return _copy_weights(stock, BanetDepthEstimator.from_config(config), path)


def _upgrade_functional(model: keras.Model, path: str) -> BanetDepthEstimator:
    """The `BanetDepthEstimator` of a plain functional BANet model, sharing nothing with it but the weights."""
    match = _MODEL_NAME.fullmatch(model.name)
    names = {layer.name for layer in model.layers}
    if match is None or not {BACKBONE_NAME, OUTPUT_NAME} <= names:
        raise ModelFileError(f"{path}: model {model.name!r} is not a BANet model "
                             f"(expected banet_<variant>_<backbone> with layers {BACKBONE_NAME!r} and {OUTPUT_NAME!r})")
    # The depth range of such a file is only in its output layer's scale.
    config = ModelConfig(variant=match["variant"], backbone=match["backbone"],
                         input_size=tuple(int(d) for d in model.input.shape[1:3]),
                         max_depth_m=float(model.get_layer(OUTPUT_NAME).scale))
    precision = model.get_layer(BACKBONE_NAME).dtype_policy.name
    return _copy_weights(model, build_banet_from_config(config, precision), path)
