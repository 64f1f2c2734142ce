import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fmap_vpr import flatten_descriptors, pool5


def naive_pool5(fmap: np.ndarray, overlap: bool = True) -> list[float]:
    """Per-map loops in 1-based MATLAB indexing, as the reference implementation."""
    h, w = fmap.shape
    sh, sw = int(np.ceil(h / 2)), int(np.ceil(w / 2))

    def block(r0, r1, c0, c1):  # inclusive, 1-based
        return max(fmap[r - 1, c - 1] for r in range(r0, r1 + 1) for c in range(c0, c1 + 1))

    if overlap:
        rows = [(1, sh), (sh, h)]
        cols = [(1, sw), (sw, w)]
    else:
        rows = [(1, sh), (min(sh + 1, h), h)]
        cols = [(1, sw), (min(sw + 1, w), w)]
    out = [fmap.max()]
    for r in rows:
        for c in cols:
            out.append(block(r[0], r[1], c[0], c[1]))
    return out


def test_hand_computed_3x3():
    fmap = np.array([[1, 2, 3],
                     [4, 9, 5],
                     [6, 7, 8]], dtype=np.float32)[None]
    # ceil(3/2) = 2: quadrants overlap on the middle row/column, all contain the 9.
    assert pool5(fmap).tolist() == [[9, 9, 9, 9, 9]]
    # Non-overlapping: rows {1,2}/{3}, columns {1,2}/{3}.
    assert pool5(fmap, overlap=False).tolist() == [[9, 9, 5, 7, 8]]


def test_hand_computed_4x4_quadrants():
    fmap = np.zeros((1, 4, 4), dtype=np.float32)
    fmap[0, 0, 0], fmap[0, 0, 3], fmap[0, 3, 0], fmap[0, 3, 3] = 1, 2, 3, 4
    assert pool5(fmap).tolist() == [[4, 1, 2, 3, 4]]
    assert pool5(fmap, overlap=False).tolist() == [[4, 1, 2, 3, 4]]


@settings(max_examples=60, deadline=None)
@given(h=st.integers(1, 9), w=st.integers(1, 9), c=st.integers(1, 4),
       overlap=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_matches_naive_loops(h, w, c, overlap, seed):
    x = np.random.default_rng(seed).normal(size=(c, h, w)).astype(np.float32)
    expected = np.array([naive_pool5(x[i], overlap) for i in range(c)], dtype=np.float32)
    np.testing.assert_array_equal(pool5(x, overlap=overlap), expected)


def test_batch_dims_and_torch_input():
    x = torch.randn(2, 3, 6, 7, 5)
    out = pool5(x)
    assert out.shape == (2, 3, 6, 5) and out.dtype == np.float32
    np.testing.assert_array_equal(out[1, 2], pool5(x[1, 2].numpy()))


def test_flatten_is_map_major_and_masks_maps():
    pooled = np.arange(3 * 5, dtype=np.float32).reshape(3, 5)
    assert flatten_descriptors(pooled).tolist() == list(range(15))
    assert flatten_descriptors(pooled, [0, 2]).tolist() == [0, 1, 2, 3, 4, 10, 11, 12, 13, 14]


def test_bad_shapes():
    with pytest.raises(ValueError):
        pool5(np.zeros((4, 4)))
    with pytest.raises(ValueError):
        pool5(np.zeros((2, 0, 4)))
    with pytest.raises(ValueError):
        flatten_descriptors(np.zeros((3, 4)))
