"""The one resize: antialiased when shrinking (no aliasing of fine patterns), Lanczos up."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from fmap_vpr import images
from fmap_vpr.errors import FmapVprError
from fmap_vpr.images import list_images, natural_key, read_image, resize_image


def torch_antialiased(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """torch's own uint8 antialiased bicubic resize, called directly (the expectation)."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(image[:, :, None] if image.ndim == 2 else image).permute(2, 0, 1)
    out = F.interpolate(x[None], size=(height, width), mode='bicubic', antialias=True,
                        align_corners=False)[0].permute(1, 2, 0).numpy()
    return out[:, :, 0] if image.ndim == 2 else out


def test_fine_stripes_shrink_to_flat_grey():
    # One-pixel black/white columns: every output pixel covers ~4.3 input columns, so the
    # correct result is flat mid-grey. A non-antialiased Lanczos/cubic shrink samples the
    # stripes and keeps (aliased) black and white columns.
    stripes = np.zeros((540, 960, 3), np.uint8)
    stripes[:, ::2] = 255
    out = resize_image(stripes, 224, 224).astype(float)
    assert out.shape == (224, 224, 3)
    assert abs(out.mean() - 127.5) < 2 and out.std() < 10 and np.ptp(out) < 40
    aliased = cv2.resize(stripes, (224, 224), interpolation=cv2.INTER_LANCZOS4).astype(float)
    assert aliased.std() > 50  # the failure this guards against


def test_real_frames_agree_with_pil_antialiased_lanczos(shared_datasets):
    for path in sorted((shared_datasets / 'gardens_point' / 'day_right').glob('*.jpg'))[:8]:
        img = read_image(path)
        ours = resize_image(img, 224, 224).astype(int)
        pil = np.asarray(Image.fromarray(img).resize((224, 224), Image.LANCZOS)).astype(int)
        diff = np.abs(ours - pil)
        # (a plain cv2 Lanczos shrink is off by 1.5 levels on average, 12 at the 99th pct)
        assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 8, (path, diff.mean())


def test_numpy_kernel_gives_torchs_bytes_on_real_frames(shared_datasets, monkeypatch):
    """Until torch is loaded (a node starting on a cached OpenVINO model) the resize runs in
    numpy: it must give exactly the bytes torch's kernel gives, or descriptors would depend
    on when a frame arrived."""
    monkeypatch.setattr(images.lazy_torch, 'is_loaded', lambda: False)
    frames = [read_image(p) for p in
              sorted((shared_datasets / 'gardens_point' / 'night_right').glob('*.jpg'))[:3]]
    for img in frames:  # 960x540: to both networks' inputs, a crop, and odd sizes
        for height, width in ((224, 224), (227, 227), (300, 150), (540, 100), (17, 960)):
            np.testing.assert_array_equal(resize_image(img, height, width),
                                          torch_antialiased(img, height, width))
        np.testing.assert_array_equal(resize_image(img[20:480], 224, 224),
                                      torch_antialiased(np.ascontiguousarray(img[20:480]),
                                                        224, 224))


def test_numpy_kernel_gives_torchs_bytes_on_any_size(monkeypatch):
    monkeypatch.setattr(images.lazy_torch, 'is_loaded', lambda: False)
    rng = np.random.default_rng(3)
    for _ in range(12):
        h, w = (int(v) for v in rng.integers(2, 700, 2))
        img = rng.integers(0, 256, (h, w, 3) if rng.random() < 0.8 else (h, w), np.uint8)
        height, width = (int(v) for v in rng.integers(1, 400, 2))
        if height >= h and width >= w:
            height = max(1, h // 2)  # at least one axis shrinks (else it is Lanczos)
        np.testing.assert_array_equal(resize_image(img, height, width),
                                      torch_antialiased(img, height, width),
                                      err_msg=f'{img.shape} -> {height}x{width}')


def test_out_receives_the_result_on_every_path(monkeypatch):
    """``out`` (a row of the network's batch) gets exactly what a plain call returns, from
    torch's kernel writing into it, the numpy kernel, Lanczos (enlarging) and identity."""
    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    batch = np.zeros((2, 64, 48, 3), np.uint8)
    row = batch[1]
    for loaded in (True, False):
        monkeypatch.setattr(images.lazy_torch, 'is_loaded', lambda loaded=loaded: loaded)
        row[...] = 0
        assert resize_image(img, 64, 48, out=row) is row
        np.testing.assert_array_equal(batch[1], torch_antialiased(img, 64, 48))
        assert not batch[0].any()
    small = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_image(small, 64, 48, out=batch[0]),
                                  resize_image(small, 64, 48))
    same = rng.integers(0, 256, (64, 48, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_image(same, 64, 48, out=batch[0]), same)
    with pytest.raises(FmapVprError, match='out must be'):
        resize_image(img, 64, 48, out=np.zeros((64, 48), np.uint8))
    with pytest.raises(FmapVprError, match='out must be'):
        resize_image(img, 64, 48, out=np.zeros((48, 64, 3), np.uint8).transpose(1, 0, 2))


def test_grey_enlarge_and_identity():
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (32, 64), dtype=np.uint8)
    up = resize_image(grey, 224, 224)
    assert up.shape == (224, 224) and up.dtype == np.uint8
    np.testing.assert_array_equal(up, cv2.resize(grey, (224, 224),
                                                 interpolation=cv2.INTER_LANCZOS4))
    assert resize_image(grey, 32, 64) is grey
    mixed = resize_image(rng.integers(0, 256, (100, 20, 3), dtype=np.uint8), 50, 40)
    assert mixed.shape == (50, 40, 3)
    flat = np.full((90, 120, 3), 77, np.uint8)
    np.testing.assert_array_equal(resize_image(flat, 30, 40), 77)  # a constant stays so


def test_listing_is_natural_and_errors_are_clear(tmp_path):
    for name in ('img10.png', 'img2.png', 'img1.jpg', 'notes.txt'):
        (tmp_path / name).write_bytes(b'')
    assert [p.name for p in list_images(tmp_path)] == ['img1.jpg', 'img2.png', 'img10.png']
    assert [p.name for p in list_images(tmp_path, r'img1\d*\..*')] == ['img1.jpg', 'img10.png']
    assert natural_key('a10b') > natural_key('a9b')
    with pytest.raises(FmapVprError, match='does not exist'):
        list_images(tmp_path / 'missing')
    with pytest.raises(FmapVprError, match='no image files'):
        list_images(tmp_path, 'zzz')
    with pytest.raises(FmapVprError, match='cannot read image'):
        read_image(tmp_path / 'img2.png')
    assert not Path(tmp_path / 'nothing.png').exists()
