"""Every gray level of the input on the int8 grid of its normalisation, exactly.

An int8 model quantizes the normalised image `slope * x + offset` (per
channel) on one grid of 256 levels. Where the grid's step is one gray level
(`slope`), each of the 256 gray levels can land on a grid point, but only if
`offset` is a multiple of the step. mobilenet_v2's `x / 127.5 - 1` on its
range [-1, 1] has a step of 2/255 and puts every gray level half a step
between two grid points instead: int8 rounds all of them, and the
fake-quantized graph of QAT rounds them to the other side. Shifting the
normalised image by half a step (`grid_shift`) makes it exact, and the first
convolution takes the shift back (`shift_offset`): a constant on its input
is a constant on its output, except at the zero padding, whose taps then
differ by the shift (half a gray level). The torch and caffe normalisations
have one slope per channel on one per-tensor range, so a step of their grid
is not one gray level of each channel, and no shift makes them exact.

Used by the post-training int8 export (`int8.align_input_grid`, on the
calibrated model) and by QAT (`qat.tuning.align_input_grid`, on the
fake-quantized graph).
"""

from __future__ import annotations

import numpy as np


def grid_shift(slopes: np.ndarray, offsets: np.ndarray, step: float) -> np.ndarray | None:
    """The per-channel shifts that put `slopes * x + offsets` on the grid of `step` for every integer x, or None.

    None where a slope is not one step (to 1e-5): no shift makes that exact.
    A shift is at most half a step; a zero shift means the map is exact already.
    """
    slopes, offsets = np.abs(np.asarray(slopes, np.float64)), np.asarray(offsets, np.float64)
    if step <= 0 or not np.allclose(slopes, step, rtol=1e-5, atol=0.0):
        return None
    return step * np.round(offsets / step) - offsets


def shift_offset(kernel_hwio: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """What a constant `shift[i]` on input channel i adds to each output channel of a convolution (HWIO kernel)."""
    return np.einsum("hwio,i->o", np.asarray(kernel_hwio, np.float64), np.asarray(shift, np.float64))


def describe(report: dict | None) -> str:
    """One line on the normalised image's int8 grid, from an `align_input_grid` report (None: not aligned)."""
    if report is None:
        return "the normalised image's int8 grid cannot hold each gray level exactly (left as calibrated)"
    return (f"every gray level on the int8 grid of the normalised image (shifted by {report['shift'][0]:+.5f}, "
            f"taken back in {report['compensated_in']})")
