"""Raw camera encodings: Bayer (8/16 bit, four patterns), YUV 4:2:2 and 4:2:0, 16-bit RGB.

Each expected image is built independently of OpenCV: a picture of four flat colour
quadrants, mosaiced by hand (the pattern's letters are the top-left 2x2 block, row by row),
packed by hand into YUV bytes with the BT.601 limited-range formulas, or written as 10-,
12- and 16-bit words in the low bits. Real Gardens Point frames sent in each encoding
match as the same frames in rgb8 do.
"""

import numpy as np
import pytest
from sensor_msgs.msg import Image

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.image_messages import (
    SUPPORTED_ENCODINGS,
    WRITABLE_ENCODINGS,
    BitDepth,
    ImageMessageError,
    image_message_to_rgb,
)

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
    # a 12-bit raw sensor (values in the low bits): demosaiced at full depth, then scaled
    low = mosaic_by_hand(wide_by_hand(PICTURE, 12), pattern).astype('>u2' if bigendian
                                                                   else '<u2')
    for depth in (None, BitDepth(12)):
        out = image_message_to_rgb(message(low, f'bayer_{pattern}16', bigendian=bigendian),
                                   depth)
        for got, colour in zip(interiors(out), COLOURS):
            assert (got == colour).all(), (pattern, depth, got[0, 0], colour)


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
        image_message_to_rgb(Image(height=2, width=2, encoding='nv24', step=2, data=bytes(12)))
    with pytest.raises(ImageMessageError, match='even width and height'):
        image_message_to_rgb(Image(height=3, width=4, encoding='nv12', step=4, data=bytes(24)))
    with pytest.raises(ImageMessageError, match='truncated'):  # the Y plane only
        image_message_to_rgb(Image(height=4, width=4, encoding='i420', step=4, data=bytes(16)))
    with pytest.raises(ImageMessageError, match='bit_depth'):
        BitDepth(fixed=20)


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


def yuv420_by_hand(rgb: np.ndarray, kind: str, pad: int = 0) -> tuple[bytes, int]:
    """4:2:0 bytes (chroma of each 2x2 block's top-left pixel) and the Y row stride."""
    y, u, v = yuv601(rgb)
    h, w = y.shape
    step = w + pad
    rows = [np.concatenate([y[r], np.full(pad, 0xEE, np.uint8)]) for r in range(h)]
    us, vs = u[::2, ::2], v[::2, ::2]
    if kind in ('nv12', 'nv21'):
        first, second = (us, vs) if kind == 'nv12' else (vs, us)
        for r in range(h // 2):
            inter = np.empty(w, np.uint8)
            inter[0::2], inter[1::2] = first[r], second[r]
            rows.append(np.concatenate([inter, np.full(pad, 0xEE, np.uint8)]))
    else:  # I420: U plane then V plane, rows of half the stride
        for plane in (us, vs):
            rows += [np.concatenate([plane[r], np.full(pad // 2, 0xEE, np.uint8)])
                     for r in range(h // 2)]
    return np.concatenate(rows).tobytes(), step


@pytest.mark.parametrize('encoding', ['nv12', 'nv21', 'i420', 'yuv420', 'NV12'])
def test_yuv420(encoding):
    kind = encoding.lower().replace('yuv420', 'i420')
    for pad in (0, 8):
        data, step = yuv420_by_hand(PICTURE, kind, pad)
        out = image_message_to_rgb(Image(height=H, width=W, encoding=encoding, step=step,
                                         data=data))
        assert out.shape == (H, W, 3)
        assert np.abs(out.astype(int) - PICTURE).max() <= 2  # 8-bit YUV rounding
    # the test discriminates: NV12 read as NV21 (U and V swapped) is far off
    swapped = {'nv12': 'nv21', 'nv21': 'nv12', 'i420': 'nv12'}[kind]
    data, step = yuv420_by_hand(PICTURE, kind)
    wrong = image_message_to_rgb(Image(height=H, width=W, encoding=swapped, step=step,
                                       data=data))
    assert np.abs(wrong.astype(int) - PICTURE).max() > 60


def wide_by_hand(rgb: np.ndarray, bits: int) -> np.ndarray:
    """``bits``-bit values (0..2**bits-1) in 16-bit words: the colour times 2**(bits-8)."""
    return rgb.astype(np.uint16) << (bits - 8)


@pytest.mark.parametrize('encoding', ['rgb16', 'bgr16', 'rgba16', 'bgra16', 'mono16',
                                      '16UC1', '16UC3'])
@pytest.mark.parametrize('bits', [10, 12, 16])
def test_16bit_images_keep_their_real_depth(encoding, bits):
    kind = encoding.lower()
    if kind in ('mono16', '16uc1'):
        picture = np.repeat(PICTURE[:, :, 1:2], 3, axis=2)
        pixels = wide_by_hand(PICTURE[:, :, 1], bits)
    else:
        picture = PICTURE
        order = PICTURE if kind.startswith('rgb') else PICTURE[:, :, ::-1]
        if kind.endswith('a16'):
            order = np.dstack([order, np.full((H, W), 255, np.uint8)])
        pixels = wide_by_hand(order, bits)
    for bigendian in (False, True):
        msg = message(pixels.astype('>u2' if bigendian else '<u2'), encoding,
                      bigendian=bigendian)
        # the stream's range (default) and the stated depth give the picture back
        np.testing.assert_array_equal(image_message_to_rgb(msg), picture)
        np.testing.assert_array_equal(image_message_to_rgb(msg, BitDepth(bits)), picture)
    if bits < 16:  # read as 16-bit data (the top byte), the picture is (nearly) black
        dark = image_message_to_rgb(message(pixels.astype('<u2'), encoding), BitDepth(16))
        assert dark.max() <= 255 >> (16 - bits)


def test_the_streams_range_keeps_its_scale_for_dark_frames():
    depth = BitDepth()
    bright = message(wide_by_hand(PICTURE, 12).astype('<u2'), 'rgb16')
    np.testing.assert_array_equal(image_message_to_rgb(bright, depth), PICTURE)
    assert depth.seen == 12
    dim = PICTURE // 8  # its largest 12-bit value is below 1024: alone it would read as 10-bit
    dark = message(wide_by_hand(dim, 12).astype('<u2'), 'rgb16')
    np.testing.assert_array_equal(image_message_to_rgb(dark, depth), dim)
    np.testing.assert_array_equal(image_message_to_rgb(dark), np.minimum(dim * 4, 255))
    # a stated depth below the data saturates instead of wrapping
    assert image_message_to_rgb(bright, BitDepth(10)).max() == 255


@pytest.mark.parametrize('encoding', [e for e in WRITABLE_ENCODINGS
                                      if e not in ('rgb8', 'bgr8', 'mono8')])
def test_the_writer_matches_the_bytes_written_by_hand(encoding):
    from fmap_vpr.image_messages import pack_raw
    h, w, enc, step, data = pack_raw(PICTURE, encoding, 12)
    assert (h, w, enc) == (H, W, encoding)
    out = image_message_to_rgb(Image(height=h, width=w, encoding=enc, step=step, data=data))
    grey = np.round(PICTURE @ [0.299, 0.587, 0.114]).astype(np.uint8)  # BT.601 luma
    want = np.repeat(grey[:, :, None], 3, axis=2) if encoding == 'mono16' else PICTURE
    assert np.abs(out.astype(int) - want).max() <= 2
    if encoding in ('nv12', 'nv21', 'i420'):  # flat quadrants: the same bytes as by hand
        by_hand, _ = yuv420_by_hand(PICTURE, encoding)
        assert np.abs(np.frombuffer(data, np.uint8).astype(int)
                      - np.frombuffer(by_hand, np.uint8)).max() <= 1


@pytest.mark.slow
@pytest.mark.parametrize('queries', ['night_right', 'day_left'])
def test_real_frames_in_every_encoding_match_as_in_rgb8(gp, extractor, databases, queries):
    """Real queries sent as each camera format get the best matches they get in rgb8."""
    from fmap_vpr.image_messages import pack_raw
    from fmap_vpr.matching import Matcher
    from fmap_vpr.pooling import flatten_descriptors

    from node_testing import gardens_point_images

    db = ReferenceDatabase.load(databases['route'])
    matcher = Matcher(flatten_descriptors(db.descriptors, None), 20)
    frames = gardens_point_images(gp / queries, range(0, 36, 3))

    def best(encoding: str, bits: int = 12) -> list[int]:
        decoded = []
        for rgb in frames:
            h, w, enc, step, data = pack_raw(rgb, encoding, bits)
            decoded.append(image_message_to_rgb(Image(height=h, width=w, encoding=enc,
                                                      step=step, data=data), BitDepth()))
        queries = flatten_descriptors(extractor.describe(decoded), None)
        units, sims = matcher.batch_similarities(queries)
        return [int(b) for b in matcher.match_similarities(units, sims)[0]]

    want = best('rgb8')
    assert np.mean(np.abs(np.array(want) - np.arange(0, 36, 3)) <= 2) >= 0.5  # real matches
    # night_right is grey: its mono and colour forms are the same picture
    for encoding in WRITABLE_ENCODINGS[1:]:
        if queries == 'night_right' or 'mono' not in encoding:
            assert best(encoding) == want, encoding
    assert best('rgb16', 10) == want and best('bgr16', 16) == want
