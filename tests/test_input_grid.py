"""The input normalisation's int8 grid: which shift makes every gray level exact, and what it costs the first conv."""

import numpy as np
import pytest
from conftest import run_tflite

from banet_tf.deploy.input_grid import grid_shift, shift_offset
from banet_tf.layers import preprocess_images

LEVELS = np.arange(256, dtype=np.float64)


def _affine(mode):
    """Per-channel slope and offset of a preprocessing mode, read off the layer's function."""
    ends = np.asarray(preprocess_images(np.array([[[[0.0] * 3, [1.0] * 3]]], np.float32), mode), np.float64)[0, 0]
    return ends[1] - ends[0], ends[0]


def test_mobilenet_v2s_normalisation_is_made_exact_by_half_a_step():
    slopes, offsets = _affine("tf")
    step = 2 / 255  # [-1, 1] on 256 levels
    shift = grid_shift(slopes, offsets, step)
    assert np.abs(shift) == pytest.approx([1 / 255] * 3, rel=1e-6)
    on_grid = (slopes[None] * LEVELS[:, None] + offsets[None] + shift[None]) / step
    assert np.max(np.abs(on_grid - np.round(on_grid))) < 1e-4  # float32 slopes
    # Without the shift, every level is a rounding tie.
    ties = (slopes[None] * LEVELS[:, None] + offsets[None]) / step
    assert np.abs(ties - np.floor(ties)) == pytest.approx(np.full(ties.shape, 0.5), abs=1e-4)


def test_a_normalisation_already_on_its_grid_needs_no_shift():
    assert grid_shift([0.5, 0.5], [-64.0, 1.5], 0.5) == pytest.approx([0.0, 0.0])


def test_slopes_other_than_one_step_cannot_be_made_exact():
    # torch mode: one slope per channel, none of them a step of the one per-tensor range.
    slopes, offsets = _affine("torch")
    low, high = offsets.min(), (255 * slopes + offsets).max()
    assert grid_shift(slopes, offsets, (high - low) / 255) is None
    assert grid_shift([1.0], [0.0], 0.0) is None


def test_the_first_convolution_sees_the_shift_as_a_constant_per_output_channel():
    rng = np.random.default_rng(0)
    kernel = rng.normal(size=(3, 3, 3, 5))
    shift = np.array([1 / 255, -1 / 255, 0.5 / 255])
    image = rng.uniform(-1, 1, size=(6, 7, 3))

    def valid_conv(x):
        return np.stack([np.einsum("hwi,hwio->o", x[r:r + 3, c:c + 3], kernel)
                         for r in range(x.shape[0] - 2) for c in range(x.shape[1] - 2)])

    offset = valid_conv(image + shift) - valid_conv(image)
    assert offset == pytest.approx(np.broadcast_to(shift_offset(kernel, shift), offset.shape), abs=1e-12)


def test_the_post_training_shift_leaves_the_calibrated_models_function_alone():
    # On a calibrated float model (what the int8 export quantizes): the normalised image moves by half a
    # step, and the convolution's bias takes it back, away from its zero padding (last row and column).
    import keras
    import tensorflow as tf

    from banet_tf.deploy import input_grid, int8
    from banet_tf.layers import ImagePreprocessing

    images = keras.Input((16, 24, 3))
    normalised = ImagePreprocessing("tf", name="preprocessing")(images)
    model = keras.Model(images, keras.layers.Conv2D(4, 3, strides=2, padding="same", name="conv")(normalised))
    float_content = tf.lite.TFLiteConverter.from_keras_model(model).convert()
    rng = np.random.default_rng(0)
    samples = [rng.uniform(0, 200, (1, 16, 24, 3)).astype(np.float32) for _ in range(4)]
    converter = tf.lite.TFLiteConverter.from_keras_model(model)
    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    converter.representative_dataset = lambda: ([x] for x in samples)
    debugger = tf.lite.experimental.QuantizationDebugger(converter=converter,
                                                         debug_dataset=lambda: ([x] for x in samples[:1]))
    maps = int8.preprocessing_maps(float_content)
    ranged = input_grid.full_input_range(debugger.calibrated_model, maps)
    # Each map of the normalisation gets its own exact range over [0, 255]: x / 127.5 on [0, 2] (one gray
    # level a step), x / 127.5 - 1 on [-1, 1]; the input [0, 255].
    from tensorflow.lite.tools import flatbuffer_utils

    tensors = flatbuffer_utils.convert_bytearray_to_object(bytearray(ranged)).subgraphs[0].tensors
    recorded = sorted((round(t.quantization.min[0], 5), round(t.quantization.max[0], 5)) for t in tensors
                      if (t.name.decode() in maps) and t.quantization is not None and t.quantization.min is not None)
    assert recorded == [(-1.0, 1.0), (0.0, 2.0), (0.0, 255.0)], recorded
    aligned, grid = input_grid.align_input_grid(ranged, maps)
    assert grid is not None and grid["compensated_in"] == "conv", grid
    assert grid["range"] == pytest.approx([-256 / 255, 254 / 255], abs=1e-6)

    x = np.round(rng.uniform(0, 255, (1, 16, 24, 3))).astype(np.float32)
    before, after = run_tflite(debugger.calibrated_model, x), run_tflite(aligned, x)
    assert np.max(np.abs(after[:-1, :-1] - before[:-1, :-1])) < 1e-5
    assert np.max(np.abs(after[-1] - before[-1])) > 1e-4  # the padded taps: half a gray level, not taken back


def test_the_alignment_is_described_in_one_line():
    from banet_tf.deploy.input_grid import describe

    line = describe({"shift": [-1 / 255] * 3, "compensated_in": "Conv1"})
    assert line == ("every gray level on the int8 grid of the normalised image "
                    "(shifted by -0.00392, taken back in Conv1)")
    assert "left as calibrated" in describe(None)
