"""Convolutions of a few maps computed on blocks of pixels: the form Eq. 1's attention takes.

A `k x k` convolution from and to a handful of maps (the attention's 5 -> 5,
the local context's one map each) leaves a CPU's GEMM kernels mostly idle.
The same convolution on blocks of `p x q` pixels (`to_blocks`, a
space-to-depth) has `p*q` times the channels on `1/(p*q)` of the pixels, and
exactly the same outputs (`space_to_depth_kernel_index`). On top of that,
the attention's n kernels (each over its own maps, `attention_inputs`) run
as one or two dense convolutions or one grouped convolution, whichever
executes the fewest of the zeros between maps (`directional_attention`).
Each form is the plain convolution, values and gradients
(`tests/test_blocks.py`).
"""

from __future__ import annotations

import functools

import numpy as np
import tensorflow as tf

from banet_tf.fast.integer import depth_to_space, space_to_depth
from banet_tf.fast.planes import from_planes, to_planes


def assemble_attention_kernel(kernels, ranges, dtype="float32", maps=None):
    """One (k, k, m, n) kernel from the n kernels of `a_i`, each (k, k, hi - lo, 1) over maps `[lo, hi)` of m.

    Column i holds `a_i`'s kernel at input channels `[lo, hi)` and exact zeros
    elsewhere, so one convolution computes all n maps. `maps` (m) defaults
    to n.
    """
    m = len(ranges) if maps is None else maps
    columns = []
    for kernel, (lo, hi) in zip(kernels, ranges, strict=True):
        kernel = tf.cast(kernel, dtype)
        columns.append(tf.pad(kernel, [[0, 0], [0, 0], [lo, m - hi], [0, 0]]) if (lo, hi) != (0, m) else kernel)
    return tf.concat(columns, axis=3)


# The attention and local-context convolutions run on blocks of 2 rows x 4
# columns of the maps (`conv_same_on_blocks`).
ATTENTION_BLOCK = (2, 4)


def block_shape(block) -> tuple[int, int]:
    """`(rows, columns)` of a block: an int `b` is `(b, b)`; the columns must be a multiple of the rows."""
    rows, columns = (block, block) if isinstance(block, int) else (int(block[0]), int(block[1]))
    if rows < 1 or columns < rows or columns % rows:
        raise ValueError(f"A block's columns must be a positive multiple of its rows. Received: block={block!r}")
    return rows, columns


def _block_channel(row: int, column: int, rows: int) -> int:
    """The position of sub-pixel `(row, column)` among a block's `rows * columns` (see `to_blocks`)."""
    return (column // rows) * rows * rows + row * rows + column % rows


@functools.cache
def space_to_depth_kernel_index(k: int, n_in: int, n_out: int, block) -> np.ndarray:
    """Where each tap of a kernel on `to_blocks` blocks comes from in a flat `(k, k, n_in, n_out)` one.

    A stride-1 `SAME` convolution with an odd `k x k` kernel on a map whose
    sides are multiples of the block's equals, exactly, a stride-1 `SAME`
    convolution on the map's blocks (`to_blocks`, `p x q` pixels each)
    followed by `from_blocks`; the block kernel is
    `(2 * ceil((k // 2) / p) + 1, 2 * ceil((k // 2) / q) + 1, p*q*n_in, p*q*n_out)`.
    Output sub-pixel `(a_o, c_o)` of block `(y, x)` is pixel
    `(p*y + a_o, q*x + c_o)`; its tap `(u, v)` reads pixel
    `(p*y + a_o + u - k//2, q*x + c_o + v - k//2)`, which is sub-pixel
    `(a_i, c_i)` of block `(y + dy, x + dx)`. Zero padding outside the map is
    zero padding outside the blocks, as the sides divide by the block's.

    Returns:
        int array of the block kernel's shape; entries that no tap maps to
        hold `k * k * n_in * n_out`, the index of an appended zero.
    """
    rows, columns = block_shape(block)
    r = k // 2
    r_rows, r_columns = -(-r // rows), -(-r // columns)
    index = np.full((2 * r_rows + 1, 2 * r_columns + 1, rows * columns * n_in, rows * columns * n_out),
                    k * k * n_in * n_out)
    taps = np.arange(k * k * n_in * n_out).reshape(k, k, n_in, n_out)
    for a_o in range(rows):
        for c_o in range(columns):
            out = _block_channel(a_o, c_o, rows) * n_out
            for u in range(k):
                dy, a_i = divmod(a_o + u - r, rows)
                for v in range(k):
                    dx, c_i = divmod(c_o + v - r, columns)
                    inp = _block_channel(a_i, c_i, rows) * n_in
                    index[dy + r_rows, dx + r_columns, inp:inp + n_in, out:out + n_out] = taps[u, v]
    return index


def block_kernel(kernel, block):
    """The kernel of `kernel`'s convolution on `to_blocks` blocks, gathered from its taps (exact zeros elsewhere)."""
    k, _, n_in, n_out = (int(d) for d in kernel.shape)
    index = space_to_depth_kernel_index(k, n_in, n_out, block_shape(block))
    return tf.gather(tf.concat([tf.reshape(kernel, [-1]), tf.zeros([1], kernel.dtype)], axis=0), index)


def to_blocks(x, block):
    """(B, H, W, C) to (B, H/p, W/q, p*q*C): each `p x q` block of pixels as one pixel.

    `space_to_depth(p)`, then a reshape that joins `q/p` neighbouring columns
    of `p x p` blocks: no data moves for it (NHWC). Sub-pixel `(a, c)` of a
    block is at channels `_block_channel(a, c, p) * C` onwards.
    """
    rows, columns = block_shape(block)
    _, h, w, c = x.shape
    if rows > 1:
        x = space_to_depth(x, rows)
    if columns > rows:
        x = tf.reshape(x, [-1, h // rows, w // columns, rows * columns * c])
    return x


def from_blocks(x, block):
    """The inverse of `to_blocks`."""
    rows, columns = block_shape(block)
    _, h, w, c = x.shape
    if columns > rows:
        x = tf.reshape(x, [-1, h, w * (columns // rows), c // (columns // rows)])
    return depth_to_space(x, rows) if rows > 1 else x


def conv_same_on_blocks(x, kernel, bias=None, block=ATTENTION_BLOCK):
    """`conv2d(x, kernel, SAME) + bias` computed on blocks of `x` (`to_blocks`); `bias=None` adds none.

    The same function (`space_to_depth_kernel_index`); for maps with few
    channels it is much cheaper, as a convolution with p*q times the channels
    on 1/(p*q) of the pixels suits the CPU's GEMM kernels (2x4 blocks were
    the fastest shape measured).
    Falls back to the plain convolution when a side of `x` is unknown or does
    not divide by the block's.
    """
    rows, columns = block_shape(block)
    h, w = x.shape[1], x.shape[2]
    if rows * columns == 1 or h is None or w is None or h % rows or w % columns:
        y = tf.nn.conv2d(x, kernel, 1, "SAME")
        return y if bias is None else tf.nn.bias_add(y, bias)
    blocks = tf.nn.conv2d(to_blocks(x, (rows, columns)), block_kernel(kernel, (rows, columns)), 1, "SAME")
    if bias is not None:
        blocks = tf.nn.bias_add(blocks, tf.tile(bias, [rows * columns]))
    return from_blocks(blocks, (rows, columns))


def block_convolution(layer, x, kernel_scale=None):
    """The call of a `BlockConvolution` (Keras 3 or its tf_keras twin): `activation(conv2d(x) + bias)` on
    `layer.block`, in the layer's compute dtype; a `kernel_scale` (a scalar or one per output) multiplies
    the kernel."""
    dtype = layer.compute_dtype
    bias = tf.cast(layer.bias, dtype) if layer.use_bias else None
    kernel = tf.cast(layer.kernel, dtype)
    if kernel_scale is not None:
        kernel = kernel * tf.cast(kernel_scale, dtype)
    y = conv_same_on_blocks(tf.cast(x, dtype), kernel, bias, layer.block)
    return layer.activation(y) if layer.activation is not None else y


def attention_windows(ranges, n: int) -> tuple[int, list[int]]:
    """`(width, starts)`: the maps `[start_i, start_i + width)` that cover each output's `[lo, hi)`.

    `width` is the widest range; a narrower one gets the window that starts
    at its `lo`, or ends at map n.
    """
    width = max(hi - lo for lo, hi in ranges)
    return width, [min(lo, n - width) for lo, _ in ranges]


def windowed(ranges) -> bool:
    """Whether each output sees at most half of the maps: the case of one grouped convolution (BANet-Markov, the
    local context)."""
    return 2 * attention_windows(ranges, len(ranges))[0] <= len(ranges)


def _span(ranges) -> tuple[int, int]:
    return min(lo for lo, _ in ranges), max(hi for _, hi in ranges)


def attention_parts(ranges) -> list[tuple[int, int]]:
    """The outputs `[t0, t1)` of each dense convolution that computes them: one, or two if that executes fewer MACs.

    A convolution computes outputs `[t0, t1)` from all the maps any of them
    sees. For the forward attention of five maps, `a_1..a_3` from
    `s_1..s_3` and `a_4, a_5` from all five execute 19 of the 25 map pairs
    of one 5 -> 5 convolution (the paper's Eq. 1 has 15); so do `a_1, a_2`
    from `s_1, s_2` and `a_3..a_5` from all five, which measured slower (a
    tie goes to the smaller largest part).
    """
    def cost(part):
        lo, hi = _span(ranges[part[0]:part[1]])
        return (part[1] - part[0]) * (hi - lo)

    def key(parts):  # fewer map pairs; at a tie, the smaller largest part (measured faster)
        costs = [cost(part) for part in parts]
        return sum(costs), max(costs)

    n = len(ranges)
    return min([[(0, n)], *([(0, t), (t, n)] for t in range(1, n))], key=key)


def directional_attention(maps, kernels, biases, ranges, dtype="float32", block=ATTENTION_BLOCK, grouped=True,
                          split=True):
    """`a_1..a_n` of Eq. 1 on the stacked maps (B, H, W, n): output i is a `same`-padded convolution of maps `[lo, hi)`.

    The n convolutions run on `block`s (2x4 pixels unless told), in the form that executes the
    fewest of the zeros between maps that the assembled kernel
    (`assemble_attention_kernel`) holds:

    - when each output sees at most half of the maps (BANet-Markov, the local
      context) and `grouped`, one grouped convolution with a group per output
      (`windowed_convolution`); on CPUs whose grouped int8 convolutions are
      slow the export turns `grouped` off (`banet_tf.deploy.forms`);
    - when two convolutions, each for a run of outputs and the maps they see,
      execute fewer map pairs than one (`attention_parts`: the forward and
      backward attention) and `split`, those two (`split_convolution`); where
      float32 runs one dense convolution faster than two smaller ones (the
      AVX2 EPYCs) the export turns `split` off;
    - otherwise one dense convolution (`conv_same_on_blocks`).
    """
    kernels = [tf.cast(kernel, dtype) for kernel in kernels]
    bias = tf.cast(tf.concat(biases, axis=0), dtype)
    rows, columns = block_shape(block)
    _, h, w, n = maps.shape
    if h is not None and w is not None and not h % rows and not w % columns:
        if grouped and windowed(ranges):
            return windowed_convolution(maps, kernels, bias, ranges, block)
        parts = attention_parts(ranges) if split else [(0, len(ranges))]
        if len(parts) > 1:
            return split_convolution(maps, kernels, bias, ranges, parts, block)
    return conv_same_on_blocks(maps, assemble_attention_kernel(kernels, ranges, dtype), bias, block)


def grouped_conv_same(x, kernel, groups: int):
    """`SAME` stride-1 convolution of `x` (B, H, W, C) with a grouped kernel (kh, kw, C / groups, C_out).

    Output channels `[g * C_out / groups, (g + 1) * C_out / groups)` see input
    channels `[g * C / groups, (g + 1) * C / groups)` only. TensorFlow runs the
    grouped convolution forward on a CPU but has no CPU gradient for it, so
    the gradient is that of the same convolution with the block-diagonal
    dense kernel (zeros between the groups), which is the same function.
    """
    kh, kw, c_group, c_out = (int(d) for d in kernel.shape)
    mask = np.kron(np.eye(groups, dtype="float32"), np.ones((c_group, c_out // groups), "float32"))

    @tf.custom_gradient
    def convolve(x, kernel):
        def gradient(dy):
            # The dense kernel holds group g's kernel at input channels [g * c_group, (g + 1) * c_group).
            dense = tf.tile(kernel, [1, 1, groups, 1]) * tf.constant(mask, kernel.dtype)
            dx = tf.nn.conv2d_transpose(dy, dense, tf.shape(x), 1, "SAME")
            d_dense = tf.raw_ops.Conv2DBackpropFilter(input=x, filter_sizes=tf.shape(dense), out_backprop=dy,
                                                      strides=[1, 1, 1, 1], padding="SAME")
            # Back through the mask and the tile: the groups' rows of the dense kernel's gradient, summed.
            d_kernel = tf.reduce_sum(tf.reshape(d_dense * mask, [kh, kw, groups, c_group, c_out]), axis=2)
            return dx, d_kernel

        return tf.nn.conv2d(x, kernel, 1, "SAME"), gradient

    return convolve(x, kernel)


def planes_to_blocks(planes, h: int, w: int, block=ATTENTION_BLOCK):
    """(B, m, H*W) planes to (B, H/p, W/q, m*p*q) blocks, map by map; sub-pixel `(a, c)` is `a * q + c` of its map's.

    One transpose, of (m, H/p, p, W/q, q) to (H/p, W/q, m, p, q), rather
    than a `space_to_depth` of each plane and a transpose that puts the maps
    side by side.
    """
    rows, columns = block_shape(block)
    m = planes.shape[1]
    blocks = tf.transpose(tf.reshape(planes, [-1, m, h // rows, rows, w // columns, columns]), [0, 2, 4, 1, 3, 5])
    return tf.reshape(blocks, [-1, h // rows, w // columns, m * rows * columns])


def blocks_to_planes(blocks, h: int, w: int, block=ATTENTION_BLOCK):
    """The inverse of `planes_to_blocks`."""
    rows, columns = block_shape(block)
    m = blocks.shape[-1] // (rows * columns)
    planes = tf.transpose(tf.reshape(blocks, [-1, h // rows, w // columns, m, rows, columns]), [0, 3, 1, 4, 2, 5])
    return tf.reshape(planes, [-1, m, h * w])


def planes_block_kernel(kernel, block=ATTENTION_BLOCK):
    """The kernel of `kernel`'s (k, k, m_in, m_out) convolution on `planes_to_blocks` blocks (exact zeros elsewhere)."""
    rows, columns = block_shape(block)
    sub = rows * columns
    _, _, m_in, m_out = (int(d) for d in kernel.shape)
    kernel = block_kernel(kernel, (rows, columns))  # channel: _block_channel(a, c) * maps + map
    kh, kw = int(kernel.shape[0]), int(kernel.shape[1])
    order = [_block_channel(a, c, rows) for a in range(rows) for c in range(columns)]
    kernel = tf.reshape(kernel, [kh, kw, sub, m_in, sub, m_out])
    kernel = tf.transpose(tf.gather(tf.gather(kernel, order, axis=2), order, axis=4), [0, 1, 3, 2, 5, 4])
    return tf.reshape(kernel, [kh, kw, m_in * sub, m_out * sub])


def windowed_convolution(maps, kernels, bias, ranges, block=ATTENTION_BLOCK):
    """n convolutions on the n stacked maps (B, H, W, n), convolution i (kernel (k, k, hi - lo, 1)) on maps `[lo, hi)`.

    One grouped convolution with a group per output, on blocks
    (`planes_to_blocks`) ordered window by window: output i's group holds
    the `p x q` sub-pixels of the w maps of its window (`attention_windows`),
    and its kernel is its own, zero-padded to the window. The maps go there as
    planes (`to_planes`), the windows' planes are gathered (none when
    window i is map i), and one transpose makes the blocks; the way back is
    the same. H and W must divide by the block's sides; `bias` holds the n
    biases. It executes none of the zeros of the dense kernel with a
    diagonal (the local context) or banded (BANet-Markov) structure.
    """
    rows, columns = block_shape(block)
    _, h, w, n = maps.shape
    width, starts = attention_windows(ranges, n)
    kernel = tf.concat([planes_block_kernel(tf.pad(kernel, [[0, 0], [0, 0], [lo - start, start + width - hi], [0, 0]]),
                                            block)
                        for kernel, (lo, hi), start in zip(kernels, ranges, starts, strict=True)], axis=3)
    planes = to_planes(maps)
    windows = [start + j for start in starts for j in range(width)]
    if windows != list(range(n)):
        planes = tf.gather(planes, windows, axis=1)
    out = grouped_conv_same(planes_to_blocks(planes, h, w, block), kernel, n) + tf.repeat(bias, rows * columns)
    return from_planes(blocks_to_planes(out, h, w, block), h, w)


def split_convolution(maps, kernels, bias, ranges, parts, block=ATTENTION_BLOCK):
    """n convolutions on the n stacked maps (B, H, W, n) as one dense convolution per part of the outputs.

    The parts are `attention_parts`.

    Part `[t0, t1)` convolves the planes (`to_planes`) of the maps its
    outputs see, a contiguous slice, on blocks (`planes_to_blocks`); the
    parts' output planes are concatenated. H and W must divide by the
    block's sides; `bias` holds the n biases.
    """
    rows, columns = block_shape(block)
    _, h, w, _ = maps.shape
    planes = to_planes(maps)
    outputs = []
    for t0, t1 in parts:
        lo, hi = _span(ranges[t0:t1])
        kernel = assemble_attention_kernel(kernels[t0:t1], [(a - lo, b - lo) for a, b in ranges[t0:t1]],
                                           kernels[0].dtype, maps=hi - lo)
        out = tf.nn.conv2d(planes_to_blocks(planes[:, lo:hi], h, w, block), planes_block_kernel(kernel, block), 1,
                           "SAME")
        outputs.append(blocks_to_planes(out + tf.repeat(bias[t0:t1], rows * columns), h, w, block))
    return from_planes(tf.concat(outputs, axis=1), h, w)
