"""What an image file holds, from its header alone: format, size, channels and bit depth, and the pixel limit.

Every reader of photos checks a file here before OpenCV decodes it: the
runtime (`banet_tf.runtime.imaging.read_rgb`), the demo, the dataset index
and the video reader (by its frame size). A header that promises more
pixels than the limit is refused before anything is allocated, as is one
with a zero size, a channel count the project cannot read, or a file cut
short (a PNG without its IEND chunk, a JPEG without its end-of-image
marker). PNG, JPEG, BMP and WebP are read; anything else is refused by
name. The standard library only: it runs on a device.

The limit is 100 megapixels, or `BANET_MAX_IMAGE_PIXELS` where it is set
(the runtime's `--max-pixels` sets it for one run).
"""

from __future__ import annotations

import dataclasses
import os
import struct

from banet_tf.data.headers import png_header_of
from banet_tf.errors import InputError

DEFAULT_MAX_PIXELS = 100_000_000
MAX_PIXELS_VARIABLE = "BANET_MAX_IMAGE_PIXELS"
FORMATS = ("PNG", "JPEG", "BMP", "WebP")
# PNG colour types: grey, RGB, palette, grey + alpha, RGBA.
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic), which carry the size.
_JPEG_FRAMES = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclasses.dataclass(frozen=True)
class ImageHeader:
    """An image file's format and what its header promises.

    Attributes:
        format: One of `FORMATS`.
        height, width: Pixels.
        channels: 1 (grey), 2 (grey + alpha), 3 (colour) or 4 (with alpha, or CMYK).
        bit_depth: Bits per channel sample (8, or 16 for a 16-bit PNG).
    """

    format: str
    height: int
    width: int
    channels: int
    bit_depth: int

    @property
    def pixels(self) -> int:
        return self.height * self.width


def max_pixels() -> int:
    """The pixel limit: `BANET_MAX_IMAGE_PIXELS`, or 100 megapixels.

    Raises:
        InputError: the variable is set to something other than a whole number >= 1.
    """
    text = os.environ.get(MAX_PIXELS_VARIABLE)
    if text is None:
        return DEFAULT_MAX_PIXELS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise InputError(f"{MAX_PIXELS_VARIABLE}={text!r}: the pixel limit must be a whole number >= 1")
    return value


def check_size(height: int, width: int, source: str) -> None:
    """Refuses an image of `height` x `width` that is empty or over the pixel limit, naming `source`."""
    limit = max_pixels()
    if height < 1 or width < 1:
        raise InputError(f"{source}: its header says {width} x {height} pixels; an image cannot be empty")
    if height * width > limit:
        raise InputError(f"{source}: {width} x {height} pixels ({height * width / 1e6:.1f} MP) is over the "
                         f"{limit / 1e6:g} MP limit ({MAX_PIXELS_VARIABLE} sets another); refused before decoding")


def image_header(path: str) -> ImageHeader:
    """The header of the image at `path`, checked: a known format, a size within the pixel limit, known channels.

    Raises:
        InputError: naming `path`, for an unknown format, a damaged or
            truncated header, an empty image, one over the limit, or a
            channel count or bit depth the project cannot read.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            f.seek(0, os.SEEK_END)
            size = f.tell()
            header = _parse(path, f, head, size)  # one open: the index reads tens of thousands
    except InputError:
        raise
    except (OSError, ValueError, struct.error) as error:
        raise InputError(f"{path}: not a readable image: {error}") from None
    check_size(header.height, header.width, path)
    if header.channels not in (1, 2, 3, 4) or header.bit_depth not in (1, 2, 4, 8, 16):
        raise InputError(f"{path}: a {header.format} of {header.channels} channel(s) at {header.bit_depth} bits; "
                         "1 to 4 channels of up to 16 bits are read")
    return header


def _parse(path: str, f, head: bytes, size: int) -> ImageHeader:
    if head.startswith(b"\x89PNG"):
        height, width, bit_depth, colour = png_header_of(f)
        if colour not in _PNG_CHANNELS:
            raise ValueError(f"unknown PNG colour type {colour}")
        return ImageHeader("PNG", height, width, _PNG_CHANNELS[colour], bit_depth)
    if head.startswith(b"\xff\xd8\xff"):
        return _jpeg(f, size)
    if head.startswith(b"BM") and len(head) >= 30:
        width, height = struct.unpack("<ii", head[18:26])
        bits = struct.unpack("<H", head[28:30])[0]
        if bits not in (1, 4, 8, 16, 24, 32):
            raise ValueError(f"unknown BMP bit count {bits}")
        return ImageHeader("BMP", abs(height), width, 4 if bits == 32 else 3, 8)
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return _webp(head)
    raise InputError(f"{path}: not an image this project reads ({', '.join(FORMATS)}); "
                     f"its first bytes are {head[:8]!r}")


def _jpeg(f, size: int) -> ImageHeader:
    """A JPEG's size from its start-of-frame segment, found by walking the segments from the start."""
    f.seek(size - 2)
    if size < 4 or f.read(2) != b"\xff\xd9":
        raise ValueError(f"truncated JPEG: no end-of-image marker at the end of its {size} bytes")
    at = 2
    while at + 4 <= size:
        f.seek(at)
        marker, length = _segment(f)
        if marker in _JPEG_FRAMES:
            precision, height, width, components = struct.unpack(">BHHB", f.read(6))
            return ImageHeader("JPEG", height, width, components, precision)
        if marker in (0xD9, 0xDA):  # end of image, or start of scan, before any frame header
            break
        at += 2 + length
    raise ValueError("a JPEG without a frame header (no size) before its image data")


def _segment(f) -> tuple[int, int]:
    """The marker and length of the JPEG segment at the file's position."""
    data = f.read(4)
    if len(data) < 4 or data[0] != 0xFF:
        raise ValueError("corrupt JPEG: a segment does not start with a marker")
    marker, length = data[1], struct.unpack(">H", data[2:4])[0]
    if length < 2:
        raise ValueError(f"corrupt JPEG: segment 0x{marker:02X} has length {length}")
    return marker, length


def _webp(head: bytes) -> ImageHeader:
    chunk = head[12:16]
    if chunk == b"VP8X" and len(head) >= 30:
        width = 1 + int.from_bytes(head[24:27], "little")
        height = 1 + int.from_bytes(head[27:30], "little")
        return ImageHeader("WebP", height, width, 4 if head[20] & 0x10 else 3, 8)
    if chunk == b"VP8L" and len(head) >= 25 and head[20] == 0x2F:
        bits = int.from_bytes(head[21:25], "little")
        return ImageHeader("WebP", ((bits >> 14) & 0x3FFF) + 1, (bits & 0x3FFF) + 1, 4 if bits >> 28 & 1 else 3, 8)
    if chunk == b"VP8 " and len(head) >= 30 and head[23:26] == b"\x9d\x01\x2a":
        width, height = struct.unpack("<HH", head[26:30])
        return ImageHeader("WebP", height & 0x3FFF, width & 0x3FFF, 3, 8)
    raise ValueError(f"unknown WebP chunk {chunk!r}")
