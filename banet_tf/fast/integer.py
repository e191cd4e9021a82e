"""The head's pixel moves and its softmax in the forms an integer-only quantizer covers.

`tf.nn.depth_to_space` / `space_to_depth` become DEPTH_TO_SPACE and
SPACE_TO_DEPTH under LiteRT, and the softmax on planes (`planes.
softmax_over_maps`) EXP and REDUCE_MAX: ops that the integer-only file's
quantizer (ai-edge-quantizer) leaves float, so that an accelerator without
float units would hand them to the CPU. Traced under `integer_forms()`, the
same functions take forms it quantizes: a move of pixels as a reshape, a
4-D transpose and a reshape (data moves only: exact in any precision), and
Eq. 2's softmax as one SOFTMAX over the maps' axis. The float files keep
the plain ops (faster there); `tests/test_blocks.py` proves each form equal.
"""

from __future__ import annotations

import contextlib
import contextvars

import tensorflow as tf

_INTEGER_FORMS = contextvars.ContextVar("banet_integer_forms", default=False)


@contextlib.contextmanager
def integer_forms():
    """Layers traced inside take the forms of this module (the SavedModel of the integer-only file)."""
    token = _INTEGER_FORMS.set(True)
    try:
        yield
    finally:
        _INTEGER_FORMS.reset(token)


def active() -> bool:
    """Whether the layers being traced take the integer-only forms."""
    return _INTEGER_FORMS.get()


def depth_to_space(x, block: int):
    """`tf.nn.depth_to_space(x, block)` (DCR order); under `integer_forms()` as reshapes and a 4-D transpose.

    Pixel `(h * b + i, w * b + j)`, channel `k` of the output is channel
    `(i * b + j) * C + k` of input pixel `(h, w)`: rows `(B*H, W, b, b*C)`
    with `i` before `w` once transposed are the output's rows in order.
    """
    if not active():
        return tf.nn.depth_to_space(x, block)
    _, h, w, c = x.shape
    rows = tf.reshape(x, [-1, w, block, c // block])
    return tf.reshape(tf.transpose(rows, [0, 2, 1, 3]), [-1, h * block, w * block, c // (block * block)])


def space_to_depth(x, block: int):
    """`tf.nn.space_to_depth(x, block)`, the inverse of `depth_to_space`; likewise under `integer_forms()`."""
    if not active():
        return tf.nn.space_to_depth(x, block)
    _, h, w, c = x.shape
    rows = tf.reshape(x, [-1, block, w // block, block * c])
    return tf.reshape(tf.transpose(rows, [0, 2, 1, 3]), [-1, h // block, w // block, block * block * c])
