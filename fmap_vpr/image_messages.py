"""Camera messages to RGB arrays and back: one decoder for bags, databases and nodes.

Works on any object shaped like ``sensor_msgs/Image`` (``height``, ``width``, ``encoding``,
``is_bigendian``, ``step``, ``data``) or ``sensor_msgs/CompressedImage`` (``format``,
``data``): the rclpy classes the nodes receive and the rosbags classes the bag reader
deserialises alike, so a database built from a bag and a live query are decoded by the
same code. Every malformed message raises :class:`ImageMessageError` with a one-line
reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from fmap_vpr.errors import FmapVprError

#: Encoding (lower case) -> (channels, bytes per channel). ``8uc*``/``16uc1`` follow
#: OpenCV's convention (BGR order), as cv_bridge does.
_LAYOUTS: dict[str, tuple[int, int]] = {
    'rgb8': (3, 1), 'bgr8': (3, 1), 'rgba8': (4, 1), 'bgra8': (4, 1),
    'rgb16': (3, 2), 'bgr16': (3, 2), 'rgba16': (4, 2), 'bgra16': (4, 2),
    'mono8': (1, 1), 'mono16': (1, 2),
    '8uc1': (1, 1), '8uc3': (3, 1), '8uc4': (4, 1), '16uc1': (1, 2), '16uc3': (3, 2),
    '16uc4': (4, 2),
}
#: Bayer encodings: the pattern names the top-left 2x2 block (row by row).
BAYER_PATTERNS = ('rggb', 'bggr', 'gbrg', 'grbg')
#: Packed YUV 4:2:2 (2 bytes per pixel): encoding -> OpenCV conversion to RGB. ``uyvy`` (and
#: its old name ``yuv422``) is U0 Y0 V0 Y1; ``yuyv`` (``yuv422_yuy2``) is Y0 U0 Y1 V0.
_YUV422: dict[str, int] = {'uyvy': cv2.COLOR_YUV2RGB_UYVY, 'yuv422': cv2.COLOR_YUV2RGB_UYVY,
                           'yuyv': cv2.COLOR_YUV2RGB_YUY2,
                           'yuv422_yuy2': cv2.COLOR_YUV2RGB_YUY2}
#: Planar YUV 4:2:0 (1.5 bytes per pixel, a full-size Y plane then quarter-size chroma):
#: encoding -> OpenCV conversion to RGB. NV12 interleaves U V, NV21 V U (Jetson, Android
#: cameras); I420 (GStreamer's name; ``yuv420``, ``iyuv``) has a U plane then a V plane.
_YUV420: dict[str, int] = {'nv12': cv2.COLOR_YUV2RGB_NV12, 'nv21': cv2.COLOR_YUV2RGB_NV21,
                           'i420': cv2.COLOR_YUV2RGB_I420, 'yuv420': cv2.COLOR_YUV2RGB_I420,
                           'iyuv': cv2.COLOR_YUV2RGB_I420}
#: Depths (bits) 16-bit data may really have: 10/12-bit sensors fill the low bits only.
BIT_DEPTHS = (8, 10, 12, 14, 16)
for _pattern in BAYER_PATTERNS:
    _LAYOUTS[f'bayer_{_pattern}8'] = (1, 1)
    _LAYOUTS[f'bayer_{_pattern}16'] = (1, 2)
for _name in _YUV422:
    _LAYOUTS[_name] = (2, 1)
for _name in _YUV420:
    _LAYOUTS[_name] = (1, 1)  # the Y plane; the chroma rows follow it
#: Encodings :func:`image_message_to_rgb` accepts (case does not matter).
SUPPORTED_ENCODINGS: tuple[str, ...] = (
    'rgb8', 'bgr8', 'rgba8', 'bgra8', 'rgb16', 'bgr16', 'rgba16', 'bgra16', 'mono8',
    'mono16', '8UC1', '8UC3', '8UC4', '16UC1', '16UC3', '16UC4',
    *(f'bayer_{p}{bits}' for bits in (8, 16) for p in BAYER_PATTERNS), *_YUV422, *_YUV420)
#: Compressed formats :func:`encode_compressed` writes.
COMPRESSED_FORMATS: tuple[str, ...] = ('jpeg', 'png')
#: Largest image decoded (pixels): 8K UHD is 33 MP; a larger frame (or a compressed one whose
#: header claims more, a decompression bomb) is refused before any buffer is allocated, so
#: a bad message cannot take the node's memory.
MAX_IMAGE_PIXELS = 50_000_000
#: JPEG start-of-frame markers (SOF0..SOF15 but DHT, JPG and DAC), which carry the size.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class ImageMessageError(FmapVprError):
    """An image message cannot be turned into an RGB array (the reason is the message)."""


@dataclass
class BitDepth:
    """How many bits 16-bit camera data really has, so 10/12-bit pixels are not black.

    A 12-bit sensor sends values 0..4095 in 16-bit words; keeping the top byte would leave
    them 0..15. ``fixed`` (8..16) says the depth outright (the nodes' ``bit_depth``
    parameter); 0 reads it from the stream's range: the fewest of :data:`BIT_DEPTHS` that
    hold the brightest value seen so far in this stream (one object per stream), so a
    dark frame after bright ones keeps the stream's scale instead of being stretched.
    """

    fixed: int = 0
    seen: int = BIT_DEPTHS[0]

    def __post_init__(self) -> None:
        """Check ``fixed``."""
        if self.fixed and not 8 <= self.fixed <= 16:
            raise ImageMessageError(f'bit_depth must be 0 (the stream\'s range) or 8..16, got '
                                    f'{self.fixed}')

    def bits(self, peak: int) -> int:
        """Return the depth to scale a frame whose largest value is ``peak`` by."""
        if self.fixed:
            return self.fixed
        need = next((d for d in BIT_DEPTHS if peak < 1 << d), BIT_DEPTHS[-1])
        self.seen = max(self.seen, need)
        return self.seen

    def to_8bit(self, pixels: np.ndarray) -> np.ndarray:
        """Scale 16-bit ``pixels`` to uint8 (a value above the depth saturates at 255)."""
        shift = self.bits(int(pixels.max(initial=0))) - 8
        if shift == 8:
            return (pixels >> 8).astype(np.uint8)
        scaled: np.ndarray = np.minimum(pixels >> shift, 255).astype(np.uint8)
        return scaled


def is_compressed(msg: Any) -> bool:
    """Whether ``msg`` is a ``CompressedImage`` (it has ``format`` and no ``encoding``)."""
    return hasattr(msg, 'format') and not hasattr(msg, 'encoding')


def image_message_to_rgb(msg: Any, depth: BitDepth | None = None) -> np.ndarray:
    """Return the image of an ``Image`` or ``CompressedImage`` message as uint8 (H, W, 3) RGB.

    Raw images: rgb8, bgr8, rgba8, bgra8, mono8 and their 16-bit forms rgb16, bgr16,
    rgba16, bgra16, mono16 (and 8UC1/8UC3/8UC4/16UC1/16UC3/16UC4 as mono/bgr/bgra);
    bayer_rggb8/bggr8/gbrg8/grbg8 and their 16-bit forms (demosaiced, OpenCV bilinear);
    uyvy/yuv422 and yuyv/yuv422_yuy2 (YUV 4:2:2) and nv12, nv21, i420/yuv420/iyuv (YUV
    4:2:0), BT.601 limited range; ``step`` padding is skipped. 16-bit data is scaled by its
    real depth (``depth``: fixed, or the stream's range; default: this frame's range, see
    :class:`BitDepth`). Compressed images: anything OpenCV decodes (JPEG, PNG, ...).
    """
    if is_compressed(msg):
        return compressed_to_rgb(msg.data, str(msg.format))
    return raw_to_rgb(msg, depth)


def raw_to_rgb(msg: Any, depth: BitDepth | None = None) -> np.ndarray:
    """Decode a raw ``sensor_msgs/Image``-shaped message (see :func:`image_message_to_rgb`)."""
    encoding = str(msg.encoding)
    layout = _LAYOUTS.get(encoding.lower())
    if layout is None:
        raise ImageMessageError(f'unsupported image encoding {encoding!r} (supported: '
                                f'{", ".join(SUPPORTED_ENCODINGS)})')
    channels, itemsize = layout
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise ImageMessageError(f'zero-size image ({w}x{h})')
    check_image_size(w, h)
    row_bytes = w * channels * itemsize
    if step < row_bytes:
        raise ImageMessageError(f'step {step} is smaller than one row ({w} px x '
                                f'{channels * itemsize} B = {row_bytes} B)')
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size == 0:
        raise ImageMessageError(f'empty image data ({w}x{h} {encoding})')
    kind = encoding.lower()
    if kind in _YUV420:
        return _yuv420_to_rgb(buf, h, w, step, kind)
    if buf.size < step * h:
        raise ImageMessageError(f'truncated image data: {buf.size} B, need step x height = '
                                f'{step} x {h} = {step * h} B')
    pixels = buf[:step * h].reshape(h, step)[:, :row_bytes]
    if kind in _YUV422:
        if w % 2:
            raise ImageMessageError(f'{encoding} needs an even width, got {w}')
        return cv2.cvtColor(np.ascontiguousarray(pixels).reshape(h, w, 2), _YUV422[kind])
    if itemsize == 2:
        wide = np.dtype('>u2' if msg.is_bigendian else '<u2')
        pixels = np.ascontiguousarray(pixels).view(wide)
        depth = depth if depth is not None else BitDepth()
        if kind.startswith('bayer_'):  # demosaic at full depth, then scale
            return depth.to_8bit(demosaic(pixels.astype(np.uint16), kind[6:10]))
        pixels = depth.to_8bit(pixels)
    if kind.startswith('bayer_'):
        return demosaic(np.ascontiguousarray(pixels), kind[6:10])
    img = pixels.reshape(h, w, channels)
    if channels == 1:
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    if encoding.lower().startswith('rgb'):
        return np.ascontiguousarray(img[:, :, :3])
    return np.ascontiguousarray(img[:, :, 2::-1])  # bgr8, bgra8, 8UC3, 8UC4


def _yuv420_to_rgb(buf: np.ndarray, h: int, w: int, step: int, kind: str) -> np.ndarray:
    """Decode YUV 4:2:0 planes whose rows are ``step`` bytes (chroma rows: half of it in I420)."""
    if w % 2 or h % 2:
        raise ImageMessageError(f'{kind} needs an even width and height, got {w}x{h}')
    chroma_step = step if kind.startswith('nv') else step // 2
    need = step * h + chroma_step * h // 2 * (1 if kind.startswith('nv') else 2)
    if buf.size < need:
        raise ImageMessageError(f'truncated image data: {buf.size} B, need {need} B for '
                                f'{w}x{h} {kind} (Y plane of step x height = {step} x {h} B, '
                                'then the chroma)')
    y = buf[:step * h].reshape(h, step)[:, :w]
    if kind.startswith('nv'):  # one interleaved chroma plane, h/2 rows of w bytes
        chroma = buf[step * h:need].reshape(h // 2, step)[:, :w]
        planes = np.concatenate([y, chroma])
    else:  # U then V, each h/2 rows of w/2 bytes, which OpenCV wants end to end
        u, v = (buf[start:start + chroma_step * h // 2].reshape(h // 2, chroma_step)[:, :w // 2]
                for start in (step * h, step * h + chroma_step * h // 2))
        planes = np.concatenate([y.ravel(), u.ravel(), v.ravel()]).reshape(h * 3 // 2, w)
    return cv2.cvtColor(np.ascontiguousarray(planes), _YUV420[kind])


def bayer_code(pattern: str) -> int:
    """OpenCV code demosaicing Bayer ``pattern`` (top-left 2x2, e.g. 'gbrg') to RGB.

    OpenCV's historical names describe the second row's second and third pixels, so ROS
    ``rggb`` is ``COLOR_BayerBG2RGB``; OpenCV 5 adds pattern-true aliases.
    """
    pattern = pattern.lower()
    if pattern not in BAYER_PATTERNS:
        raise ImageMessageError(f'unknown Bayer pattern {pattern!r} (one of '
                                f'{", ".join(BAYER_PATTERNS)})')
    modern = getattr(cv2, f'COLOR_Bayer{pattern.upper()}2RGB', None)
    if modern is not None:
        return int(modern)
    legacy = {'gbrg': 'GR', 'rggb': 'BG', 'grbg': 'GB', 'bggr': 'RG'}[pattern]
    return int(getattr(cv2, f'COLOR_Bayer{legacy}2RGB'))


def demosaic(raw: np.ndarray, pattern: str) -> np.ndarray:
    """Demosaic a raw 8- or 16-bit Bayer image (``pattern`` like 'gbrg') to RGB, same depth."""
    return cv2.cvtColor(np.ascontiguousarray(raw), bayer_code(pattern))


def compressed_to_rgb(data: Any, fmt: str = '') -> np.ndarray:
    """Decode compressed image bytes (JPEG, PNG, ... anything OpenCV reads) to RGB uint8."""
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size == 0:
        raise ImageMessageError(f'empty compressed image data (format {fmt!r})')
    size = compressed_image_size(buf.tobytes()[:65536])
    if size is not None:
        check_image_size(*size)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise ImageMessageError(f'cannot decode compressed image ({buf.size} B, format '
                                f'{fmt!r}): corrupt or truncated data')
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def check_image_size(width: int, height: int) -> None:
    """Raise :class:`ImageMessageError` if a ``width`` x ``height`` image is too large."""
    if width * height > MAX_IMAGE_PIXELS:
        raise ImageMessageError(f'image too large: {width}x{height} = {width * height} px '
                                f'(at most {MAX_IMAGE_PIXELS} px are decoded)')


def compressed_image_size(head: bytes) -> tuple[int, int] | None:
    """Return (width, height) from a PNG or JPEG header, or None if it does not say.

    ``head`` is the start of the file (a JPEG's size is in its first start-of-frame
    segment, after the tables).
    """
    if head[:8] == b'\x89PNG\r\n\x1a\n' and len(head) >= 24 and head[12:16] == b'IHDR':
        return int.from_bytes(head[16:20], 'big'), int.from_bytes(head[20:24], 'big')
    if head[:2] != b'\xff\xd8':
        return None
    pos = 2
    while pos + 4 <= len(head):
        if head[pos] != 0xFF:
            return None
        marker = head[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            pos += 2
            continue
        length = int.from_bytes(head[pos + 2:pos + 4], 'big')
        if marker in _JPEG_SOF:
            if pos + 9 > len(head):
                return None
            return (int.from_bytes(head[pos + 7:pos + 9], 'big'),
                    int.from_bytes(head[pos + 5:pos + 7], 'big'))
        pos += 2 + length
    return None


#: Encodings :func:`pack_raw` writes.
WRITABLE_ENCODINGS: tuple[str, ...] = ('rgb8', 'bgr8', 'mono8', 'rgb16', 'bgr16', 'rgba16',
                                       'bgra16', 'mono16', 'nv12', 'nv21', 'i420')


def pack_raw(image: np.ndarray, encoding: str | None = None, bit_depth: int = 16
             ) -> tuple[int, int, str, int, bytes]:
    """Lay out an RGB (H, W, 3) or grey (H, W) uint8 image as ``Image`` fields.

    ``encoding`` is one of :data:`WRITABLE_ENCODINGS`: rgb8 (default for colour), bgr8,
    mono8 (default for grey; colour is converted), the 16-bit forms with values of
    ``bit_depth`` bits in the low bits (little endian; 255 becomes ``2**bit_depth - 1``),
    or YUV 4:2:0 (nv12, nv21, i420: BT.601 limited range, even width and height, as a
    Jetson or GStreamer camera sends them). Returns ``(height, width, encoding, step, data)``.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3
                                                            and image.shape[2] == 3)):
        raise ImageMessageError(f'expected an HxW or HxWx3 uint8 image, got {image.dtype} '
                                f'{image.shape}')
    if encoding is None:
        encoding = 'mono8' if image.ndim == 2 else 'rgb8'
    if encoding not in WRITABLE_ENCODINGS or (image.ndim == 2
                                              and not encoding.startswith('mono')):
        raise ImageMessageError(f'cannot write a {image.shape} image as {encoding!r} '
                                f'(one of {", ".join(WRITABLE_ENCODINGS)}; grey: mono8, '
                                'mono16)')
    if encoding.startswith('mono') and image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    height, width = image.shape[:2]
    if encoding in _YUV420:
        if width % 2 or height % 2:
            raise ImageMessageError(f'{encoding} needs an even width and height, got '
                                    f'{width}x{height}')
        planes = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2YUV_I420)
        if encoding != 'i420':
            u, v = (planes[height + i * height // 4:height + (i + 1) * height // 4]
                    .reshape(height // 2, width // 2) for i in (0, 1))
            pair = (u, v) if encoding == 'nv12' else (v, u)
            planes = np.concatenate([planes[:height],
                                     np.stack(pair, axis=-1).reshape(height // 2, width)])
        return height, width, encoding, width, planes.tobytes()
    pixels = image
    if encoding[:3] == 'bgr':
        pixels = pixels[:, :, ::-1]
    if encoding.endswith('16'):
        if not 8 <= bit_depth <= 16:
            raise ImageMessageError(f'bit_depth must be 8..16, got {bit_depth}')
        if encoding in ('rgba16', 'bgra16'):
            pixels = np.dstack([pixels, np.full((height, width), 255, np.uint8)])
        top = (1 << bit_depth) - 1
        pixels = ((pixels.astype(np.uint32) * top + 127) // 255).astype('<u2')
    pixels = np.ascontiguousarray(pixels)
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    return height, width, encoding, width * channels * pixels.itemsize, pixels.tobytes()


def encode_compressed(image: np.ndarray, fmt: str = 'jpeg', quality: int = 90
                      ) -> tuple[str, bytes]:
    """Encode an RGB or grey uint8 image as JPEG or PNG; returns ``(format field, bytes)``.

    The format field follows image_transport: ``"rgb8; jpeg compressed bgr8"``.
    """
    fmt = 'jpeg' if fmt == 'jpg' else fmt
    if fmt not in COMPRESSED_FORMATS:
        raise ImageMessageError(f'unknown compressed image format {fmt!r} '
                                f'(one of {", ".join(COMPRESSED_FORMATS)})')
    image = np.asarray(image)
    grey = image.ndim == 2
    pixels = image if grey else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == 'jpeg' else []
    ok, buf = cv2.imencode('.jpg' if fmt == 'jpeg' else '.png', pixels, params)
    if not ok:
        raise ImageMessageError(f'OpenCV could not encode a {image.shape} image as {fmt}')
    field = f'mono8; {fmt} compressed mono8' if grey else f'rgb8; {fmt} compressed bgr8'
    return field, buf.tobytes()
