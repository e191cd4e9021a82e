"""Quantization-aware fine-tuning with tensorflow-model-optimization, then an int8 `.tflite`.

    python deploy/export_tflite.py --qat --qat-steps 100     # the usual way: the export runs this package

    python -m banet_tf.deploy.qat --model runs/r/best.keras --data "$(jq -c .data runs/r/config.json)" \\
        --split train --steps 100 --out banet_qat_int8.tflite

`deploy/export_tflite.py --qat` runs this module in its own process: tfmot
works on tf_keras models only, and importing it turns `tf.keras` into tf_keras
for the whole process. The run's Keras 3 model is rebuilt in tf_keras
(`banet_tf.deploy.qat.rewrite`, with the twins of `banet_tf.deploy.legacy`), fake-quantization is inserted with tfmot's
default 8-bit scheme (depthwise kernels per output channel, as the converter
quantizes them: `QuantizeScheme`), and the model is fine-tuned for K steps on the run's
own training pipeline, towards the float model's own depth (distillation; or,
with `--target ground-truth`, on the ground truth with the run's loss). It
is then converted with builtin int8 ops only, taking uint8 RGB as the PTQ
model does. `deploy/export_tflite.py` then corrects the converted model's
depth scale against the float32 `.tflite`, as for post-training int8
(`banet_tf.deploy.depth_scale`).

The per-pixel affine layers (the input normalisation and the BNs that no
convolution precedes) become 1x1 convolutions of the same function, so that
they are quantized like any convolution rather than left float; BN
statistics are frozen during the fine-tune. As in the post-training export,
the attention D2S modules' output BNs are folded into the layers before
them (`banet_tf.deploy.fold`; frozen, their scales and offsets go into
those layers' weights), and the head takes the forms that the int8 export
kept (`--forms`): the attention layers', and the fusion and stage
convolutions on blocks where int8 keeps them so (plain ones are stock
Conv2D layers); the global context's pooling and
upsampling are the Keras 3 layers' matrix products on the maps' planes, as
stock Dense layers with frozen kernels. What is quantized mirrors the
PTQ export: the backbone, the D2S modules and the
attention convolutions are int8; Eq. 2's softmax, Eq. 3's product and sum,
the sigmoid and the scaling to metres are left without fake-quantization, so
the converter keeps them float and the depth is float32 metres, not 256
levels.

The fake-quantized graph is made to be the graph that the converter writes,
so that the fine-tune corrects the deployed model's error and no other:
depthwise kernels per channel; the stage convolutions whose maps stay float
with weights fake-quantized only (`WeightsOnlyQuantizeConfig`); the attention
kernels left to the converter (see `_config_for`).

A process that runs QAT sets `TF_USE_LEGACY_KERAS=1` before TensorFlow loads (`python -m banet_tf.deploy.qat`
does, in `__main__`): tfmot takes tf_keras through `tf.keras`. Importing this package loads neither: its names
below come from their modules when first asked for, so that `banet_tf.deploy.qat.rewrite` (the tf_keras
rebuild, which tfmot does not need) can be imported in a Keras 3 process.
"""

import importlib

_EXPORTS = {
    "main": "cli",
    "convert_qat": "convert",
    **dict.fromkeys(("FLOAT_LAYERS", "DepthwiseWeightsQuantizer", "NoQuantizeConfig", "OutputQuantizeConfig",
                     "QuantizeScheme", "WeightsOnlyQuantizeConfig", "quantize_configs", "quantize_model"), "schemes"),
    **dict.fromkeys(("align_input_grid", "difference_from_float", "distillation_loss", "fine_tune",
                     "initialise_ranges", "range_pins", "shift_input_normalisation"), "tuning"),
}
_MODULES = ("cli", "convert", "rewrite", "schemes", "tuning")

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    """The package's names and modules, imported on first use (PEP 562; see above why)."""
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
