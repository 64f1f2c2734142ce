"""``sensor_msgs/Image`` and ``CompressedImage`` to uint8 RGB arrays, with input checks.

Every malformed message raises :class:`ImageConversionError` with a one-line reason, so a
node can log it and keep running.
"""

from __future__ import annotations

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage, Image

from fmap_vpr.errors import FmapVprError

# encoding -> (channels, numpy dtype); OpenCV-style type names for the 8/16-bit cases too.
_LAYOUTS = {
    'rgb8': (3, np.uint8), 'bgr8': (3, np.uint8), 'rgba8': (4, np.uint8),
    'bgra8': (4, np.uint8), 'mono8': (1, np.uint8), 'mono16': (1, np.uint16),
    '8UC1': (1, np.uint8), '8UC3': (3, np.uint8), '8UC4': (4, np.uint8),
    '16UC1': (1, np.uint16),
}
#: Encodings :func:`image_to_rgb` accepts.
SUPPORTED_ENCODINGS = tuple(_LAYOUTS)


class ImageConversionError(FmapVprError):
    """An image message cannot be turned into an RGB array (the reason is the message)."""


def image_to_rgb(msg: Image) -> np.ndarray:
    """Return the image of ``msg`` as a contiguous uint8 (H, W, 3) RGB array.

    Supports rgb8, bgr8, rgba8, bgra8, mono8 and mono16 (8UC1/8UC3/8UC4/16UC1 as
    mono8/bgr8/bgra8/mono16, OpenCV's convention). 16-bit images are scaled to 8 bits by
    their top byte. Checks sizes, ``step`` and the data length.
    """
    enc = msg.encoding
    if enc not in _LAYOUTS:
        raise ImageConversionError(
            f'unsupported image encoding {enc!r} (supported: {", ".join(SUPPORTED_ENCODINGS)})')
    channels, dtype = _LAYOUTS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise ImageConversionError(f'zero-size image ({w}x{h})')
    itemsize = np.dtype(dtype).itemsize
    row_bytes = w * channels * itemsize
    if step < row_bytes:
        raise ImageConversionError(
            f'step {step} is smaller than one row ({w} px x {channels * itemsize} B = '
            f'{row_bytes} B)')
    data = msg.data
    size = len(data)
    if size == 0:
        raise ImageConversionError(f'empty image data ({w}x{h} {enc})')
    if size < step * h:
        raise ImageConversionError(
            f'truncated image data: {size} B, need step x height = {step} x {h} = '
            f'{step * h} B')
    buf = np.frombuffer(data, dtype=np.uint8, count=step * h).reshape(h, step)
    pixels = buf[:, :row_bytes]
    if itemsize == 1:
        img = pixels.reshape(h, w, channels)
    else:
        order = '>' if msg.is_bigendian else '<'
        wide = np.frombuffer(pixels.tobytes(), dtype=np.dtype(dtype).newbyteorder(order))
        img = (wide.reshape(h, w, channels) >> 8).astype(np.uint8)
    if channels == 1:
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    if enc in ('rgb8',):
        return np.ascontiguousarray(img)
    if enc in ('rgba8',):
        return np.ascontiguousarray(img[:, :, :3])
    # bgr8, bgra8, 8UC3, 8UC4
    return np.ascontiguousarray(img[:, :, 2::-1])


def compressed_to_rgb(msg: CompressedImage) -> np.ndarray:
    """Decode a ``CompressedImage`` (JPEG, PNG, ... anything OpenCV reads) to RGB uint8."""
    if len(msg.data) == 0:
        raise ImageConversionError(f'empty compressed image data (format {msg.format!r})')
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ImageConversionError(
            f'cannot decode compressed image ({len(msg.data)} B, format {msg.format!r}): '
            'corrupt or truncated data')
    return np.ascontiguousarray(img[:, :, ::-1])


def message_to_rgb(msg) -> np.ndarray:
    """Convert an ``Image`` or ``CompressedImage`` message to RGB uint8."""
    if isinstance(msg, CompressedImage):
        return compressed_to_rgb(msg)
    return image_to_rgb(msg)


def rgb_to_image(rgb: np.ndarray, header=None, encoding: str = 'rgb8') -> Image:
    """Build an ``Image`` from a uint8 (H, W, 3) RGB array (encoding rgb8, bgr8 or mono8)."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f'expected an (H, W, 3) RGB array, got {rgb.shape}')
    if encoding == 'rgb8':
        pixels = rgb
    elif encoding == 'bgr8':
        pixels = rgb[:, :, ::-1]
    elif encoding == 'mono8':
        pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[:, :, None]
    else:
        raise ValueError(f'rgb_to_image cannot write encoding {encoding!r}')
    pixels = np.ascontiguousarray(pixels)
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(pixels.shape[0]), int(pixels.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(pixels.shape[1] * pixels.shape[2])
    msg.data = pixels.tobytes()
    return msg


def rgb_to_compressed(rgb: np.ndarray, header=None, fmt: str = 'jpeg',
                      quality: int = 95) -> CompressedImage:
    """Build a JPEG or PNG ``CompressedImage`` from a uint8 RGB array."""
    ext = {'jpeg': '.jpg', 'jpg': '.jpg', 'png': '.png'}.get(fmt)
    if ext is None:
        raise ValueError(f'unsupported compressed format {fmt!r}')
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == '.jpg' else []
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(np.asarray(rgb)[:, :, ::-1]), params)
    if not ok:
        raise ValueError('image encoding failed')
    msg = CompressedImage()
    if header is not None:
        msg.header = header
    msg.format = 'jpeg' if ext == '.jpg' else 'png'
    msg.data = buf.tobytes()
    return msg
