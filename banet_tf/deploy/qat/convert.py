"""The fine-tuned fake-quantized model as an int8 `.tflite`."""

from __future__ import annotations

import tensorflow as tf

from banet_tf.deploy.conversion import converted, make_converter
from banet_tf.deploy.export import ExportError, check_deployable
from banet_tf.deploy.int8 import dynamic_range_convolutions


def convert_qat(qat_model, input_size) -> bytes:
    """The fine-tuned model as an int8 `.tflite`: uint8 RGB in, float32 metres out, builtin ops only."""
    h, w = input_size
    function = tf.function(lambda images: qat_model(images, training=False), autograph=False)
    concrete = function.get_concrete_function(tf.TensorSpec((1, h, w, 3), tf.float32, name="images"))
    # The converter saves what it is given as a SavedModel first. Given the Keras model, that traces every
    # layer's call again (about 80 % of the conversion's time); a module holding its variables alone
    # converts to the same bytes.
    holder = tf.Module()
    holder.model_variables = list(qat_model.variables)
    try:
        content = converted(make_converter((concrete, holder), "qat_int8"))
    except Exception as error:  # the converter raises ConverterError and plain exceptions alike
        raise ExportError(f"qat_int8 conversion failed with builtin ops only: {error}") from error
    # The convolutions whose output stays float (`WeightsOnlyQuantizeConfig`, the float layers) get
    # int8 kernels, as in the post-training int8 model; a fake-quantized kernel is already on that grid.
    return check_deployable(dynamic_range_convolutions(content), "qat_int8")
