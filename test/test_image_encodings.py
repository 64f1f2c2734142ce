"""Raw camera encodings: Bayer (8/16 bit, four patterns) and packed YUV 4:2:2.

Each expected image is built independently of OpenCV: a picture of four flat colour
quadrants, mosaiced by hand (the pattern's letters are the top-left 2x2 block, row by row)
or packed by hand into YUV 4:2:2 bytes with the BT.601 limited-range formulas.
"""

import numpy as np
import pytest
from sensor_msgs.msg import Image

from fmap_vpr.image_messages import SUPPORTED_ENCODINGS, ImageMessageError, image_message_to_rgb

H, W = 16, 16
COLOURS = np.array([[200, 100, 30], [20, 180, 240], [250, 250, 10], [60, 10, 200]], np.uint8)
QUADRANTS = ((0, 0), (0, 8), (8, 0), (8, 8))
PICTURE = np.zeros((H, W, 3), np.uint8)
for (y0, x0), colour in zip(QUADRANTS, COLOURS):
    PICTURE[y0:y0 + 8, x0:x0 + 8] = colour


def interiors(img: np.ndarray) -> list[np.ndarray]:
    """The 4x4 centre of each quadrant (bilinear demosaicing is exact there)."""
    return [img[y0 + 2:y0 + 6, x0 + 2:x0 + 6] for y0, x0 in QUADRANTS]


def mosaic_by_hand(rgb: np.ndarray, pattern: str) -> np.ndarray:
    channel = {'r': 0, 'g': 1, 'b': 2}
    raw = np.zeros(rgb.shape[:2], rgb.dtype)
    for y in range(rgb.shape[0]):
        for x in range(rgb.shape[1]):
            raw[y, x] = rgb[y, x, channel[pattern[2 * (y % 2) + x % 2]]]
    return raw


def message(pixels: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False) -> Image:
    h = pixels.shape[0]
    row = np.ascontiguousarray(pixels).reshape(h, -1).view(np.uint8)
    width = pixels.shape[1]
    if pad:
        row = np.hstack([row, np.full((h, pad), 0xEE, np.uint8)])
    return Image(height=h, width=width, encoding=encoding, is_bigendian=int(bigendian),
                 step=row.shape[1], data=row.tobytes())


@pytest.mark.parametrize('pattern', ['rggb', 'bggr', 'gbrg', 'grbg'])
def test_bayer8(pattern):
    raw = mosaic_by_hand(PICTURE, pattern)
    for pad in (0, 4):
        out = image_message_to_rgb(message(raw, f'bayer_{pattern}8', pad))
        assert out.shape == (H, W, 3) and out.dtype == np.uint8
        for got, colour in zip(interiors(out), COLOURS):
            assert (got == colour).all(), (pattern, got[0, 0], colour)
    # the test discriminates: read as another pattern, the colours are wrong
    other = {'rggb': 'bggr', 'bggr': 'rggb', 'gbrg': 'grbg', 'grbg': 'gbrg'}[pattern]
    wrong = image_message_to_rgb(message(raw, f'bayer_{other}8'))
    assert max(np.abs(g.astype(int) - c).max() for g, c in zip(interiors(wrong), COLOURS)) > 100


@pytest.mark.parametrize('pattern', ['rggb', 'bggr', 'gbrg', 'grbg'])
@pytest.mark.parametrize('bigendian', [False, True])
def test_bayer16(pattern, bigendian):
    wide = PICTURE.astype(np.uint16) * 257 + 3   # 16-bit values whose top byte is the colour
    raw = mosaic_by_hand(wide, pattern).astype('>u2' if bigendian else '<u2')
    out = image_message_to_rgb(message(raw, f'bayer_{pattern}16', bigendian=bigendian))
    assert out.dtype == np.uint8
    for got, colour in zip(interiors(out), COLOURS):
        assert (got == colour).all(), (pattern, got[0, 0], colour)


def yuv601(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r, g, b = (rgb[..., i].astype(np.float64) for i in range(3))
    y = 16 + 0.257 * r + 0.504 * g + 0.098 * b
    u = 128 - 0.148 * r - 0.291 * g + 0.439 * b
    v = 128 + 0.439 * r - 0.368 * g - 0.071 * b
    return tuple(np.clip(np.round(c), 0, 255).astype(np.uint8) for c in (y, u, v))


def pack_by_hand(rgb: np.ndarray, order: str) -> np.ndarray:
    """4:2:2 bytes: per pixel pair, ``order`` 'UYVY' or 'YUYV' (chroma of the left pixel)."""
    y, u, v = yuv601(rgb)
    h, w = y.shape
    out = np.zeros((h, 2 * w), np.uint8)
    for row in range(h):
        for pair in range(w // 2):
            x = 2 * pair
            values = {'Y0': y[row, x], 'Y1': y[row, x + 1], 'U': u[row, x], 'V': v[row, x]}
            names = ('U', 'Y0', 'V', 'Y1') if order == 'UYVY' else ('Y0', 'U', 'Y1', 'V')
            out[row, 4 * pair:4 * pair + 4] = [values[n] for n in names]
    return out


@pytest.mark.parametrize('encoding, order', [('uyvy', 'UYVY'), ('yuv422', 'UYVY'),
                                             ('yuyv', 'YUYV'), ('yuv422_yuy2', 'YUYV')])
def test_yuv422(encoding, order):
    packed = pack_by_hand(PICTURE, order)
    for pad in (0, 6):
        msg = message(packed, encoding, pad)
        msg.width = W  # two bytes per pixel
        out = image_message_to_rgb(msg)
        assert out.shape == (H, W, 3)
        assert np.abs(out.astype(int) - PICTURE).max() <= 2  # 8-bit YUV rounding
    other = 'YUYV' if order == 'UYVY' else 'UYVY'
    wrong = message(pack_by_hand(PICTURE, other), encoding)
    wrong.width = W
    assert np.abs(image_message_to_rgb(wrong).astype(int) - PICTURE).max() > 100


def test_encoding_list_and_refusals():
    for name in ('bayer_rggb8', 'bayer_grbg16', 'uyvy', 'yuv422_yuy2'):
        assert name in SUPPORTED_ENCODINGS
    odd = Image(height=2, width=3, encoding='yuyv', step=6, data=bytes(12))
    with pytest.raises(ImageMessageError, match='even width'):
        image_message_to_rgb(odd)
    with pytest.raises(ImageMessageError, match='truncated'):
        image_message_to_rgb(Image(height=4, width=4, encoding='bayer_rggb8', step=4,
                                   data=bytes(10)))
    with pytest.raises(ImageMessageError, match='unsupported'):
        image_message_to_rgb(Image(height=2, width=2, encoding='nv21', step=2, data=bytes(6)))


def test_huge_images_are_refused_before_any_buffer_is_allocated():
    from sensor_msgs.msg import CompressedImage

    from fmap_vpr.image_messages import MAX_IMAGE_PIXELS, compressed_image_size, encode_compressed
    # A header claiming 100000 x 100000 rgb8 (30 GB decoded) with 12 bytes of data.
    huge = Image(height=100_000, width=100_000, encoding='rgb8', step=300_000, data=bytes(12))
    with pytest.raises(ImageMessageError, match='too large: 100000x100000'):
        image_message_to_rgb(huge)
    # Compressed: the size comes from the header, before decoding (a decompression bomb).
    for fmt in ('jpeg', 'png'):
        field, data = encode_compressed(PICTURE[:, :12], fmt)
        assert compressed_image_size(data) == (12, H)
        assert image_message_to_rgb(CompressedImage(format=field, data=data)).shape == (H, 12, 3)
        bomb = bytearray(data)
        if fmt == 'png':  # IHDR width and height, big endian, at bytes 16..24
            bomb[16:24] = (20_000).to_bytes(4, 'big') * 2
        else:  # the first start-of-frame segment: height then width after the precision
            sof = next(i for i in range(2, len(bomb) - 1)
                       if bomb[i] == 0xFF and bomb[i + 1] in (0xC0, 0xC2))
            bomb[sof + 5:sof + 9] = (20_000).to_bytes(2, 'big') * 2
        assert compressed_image_size(bytes(bomb)) == (20_000, 20_000)
        assert MAX_IMAGE_PIXELS < 20_000 * 20_000
        with pytest.raises(ImageMessageError, match='too large: 20000x20000'):
            image_message_to_rgb(CompressedImage(format=field, data=bytes(bomb)))
    # A header the parser does not know (GIF) is left to OpenCV and its own limit.
    assert compressed_image_size(b'GIF89a....') is None
