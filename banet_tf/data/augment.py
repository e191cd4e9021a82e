"""The paper's augmentation and the input's half-sampling, as graph ops (`banet_tf.data.pipeline` runs them).

Section IV: a random crop (KITTI's 352x1216; bottom-centred in evaluation), a random horizontal flip and
colour jitter. Half-sampling averages the image over blocks, and the depth over each block's valid pixels
only, so that invalid zeros never mix into valid depth.
"""

from __future__ import annotations

import tensorflow as tf

from banet_tf.config import DataConfig


def crop_offsets(size, crop, seed, training):
    """Random crop offsets in training; bottom-centred (KITTI's benchmark crop) in evaluation."""
    room = size - crop
    if training:
        return tf.cast(tf.random.stateless_uniform([2], seed, 0, 1.0) * tf.cast(room + 1, tf.float32), tf.int32)
    return tf.stack([room[0], room[1] // 2])


def color_jitter(image, config: DataConfig, seed):
    """Brightness, contrast, saturation and hue, each by a random factor, on [0, 255] RGB.

    All four are scale-equivariant (hue and saturation come from ratios of
    the channels), so they run on [0, 255] directly and only the result is
    clipped.
    """
    seeds = tf.random.experimental.stateless_split(seed, 4)
    x = image
    if config.brightness:
        x = x * tf.random.stateless_uniform([], seeds[0], 1 - config.brightness, 1 + config.brightness)
    if config.contrast:
        x = tf.image.stateless_random_contrast(x, 1 - config.contrast, 1 + config.contrast, seeds[1])
    if config.saturation:
        x = tf.image.stateless_random_saturation(x, 1 - config.saturation, 1 + config.saturation, seeds[2])
    if config.hue:
        x = tf.image.stateless_random_hue(x, config.hue, seeds[3])
    return tf.clip_by_value(x, 0.0, 255.0)


def block_mean(x, factor):
    """The float32 mean of each factor x factor block of an (h, w, c) tensor whose sides are multiples of factor.

    Area resizing by an integer factor is exactly the block mean (as
    `tf.nn.avg_pool2d(x, factor, factor, "VALID")`, to float rounding), takes
    uint8 input directly, and is several times faster than pooling on a CPU.
    """
    shape = tf.shape(x)
    size = [x.shape[0] // factor if x.shape[0] is not None else shape[0] // factor,
            x.shape[1] // factor if x.shape[1] is not None else shape[1] // factor]
    return tf.image.resize(x, size, method="area")


def block_sum(x, factor):
    """The sum of each factor x factor block of an (h, w, 1) float tensor whose sides are multiples of factor.

    Row pairs then column pairs added as slices of reshaped views: for one
    channel about twice as fast as area resizing on a CPU.
    """
    h, w = tf.shape(x)[0] // factor, tf.shape(x)[1] // factor
    rows = tf.reshape(x, tf.stack([h, factor, w * factor]))
    rows = tf.add_n([rows[:, i] for i in range(factor)])
    cols = tf.reshape(rows, tf.stack([h, w, factor]))
    out = tf.add_n([cols[:, :, i] for i in range(factor)])[..., None]
    static = [None if d is None else d // factor for d in x.shape[:2]]
    return tf.ensure_shape(out, [*static, 1])


def downsample(image, depth, valid, factor):
    """Area-averages the image (uint8 or float) and valid-averages the depth over factor x factor blocks.

    Returns the float32 image, the depth and the validity at the low resolution.
    """
    if factor == 1:
        return tf.cast(image, tf.float32), depth, valid
    static = image.shape[:2]
    divisible = None not in static and static[0] % factor == 0 and static[1] % factor == 0
    if divisible:
        pad = lambda x: x  # noqa: E731
    else:
        size = tf.shape(image)[:2]
        padded = (size + factor - 1) // factor * factor
        pad = lambda x: tf.image.pad_to_bounding_box(x, 0, 0, padded[0], padded[1])  # noqa: E731
    weight = tf.cast(valid, tf.float32)
    count = block_sum(pad(weight), factor)
    small_valid = count > 0
    total = block_sum(pad(depth * weight), factor)
    small_depth = tf.where(small_valid, total / tf.maximum(count, 1.0), 0.0)
    small_image = block_mean(pad(image), factor)
    if not divisible:
        # Border blocks of an odd-sized image hold fewer real pixels: divide by their real share.
        small_image = small_image / tf.maximum(block_mean(pad(tf.ones_like(weight)), factor), 1e-12)
    return small_image, small_depth, small_valid
