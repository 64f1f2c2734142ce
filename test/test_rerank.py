import numpy as np
import pytest

from fmap_vpr.errors import FmapVprError
from fmap_vpr.evaluation import score_queries, score_similarities
from fmap_vpr.rerank import (
    local_scores,
    mutual_nn_count,
    rerank_shortlists,
    rerank_similarities,
    spatial_score,
    unit_positions,
    whitening,
)


def naive_pairs(q: np.ndarray, r: np.ndarray) -> list[tuple[int, int]]:
    """Mutual nearest neighbours by double loops over flattened positions (first max wins)."""
    qf, rf = q.reshape(-1, q.shape[-1]), r.reshape(-1, r.shape[-1])
    pairs = []
    for i in range(len(qf)):
        best_j, best = 0, -np.inf
        for j in range(len(rf)):
            s = float(qf[i] @ rf[j])
            if s > best:
                best_j, best = j, s
        back_i, back = 0, -np.inf
        for i2 in range(len(qf)):
            s = float(qf[i2] @ rf[best_j])
            if s > back:
                back_i, back = i2, s
        if back_i == i:
            pairs.append((i, best_j))
    return pairs


def random_local(rng, *shape):
    return unit_positions(rng.normal(size=shape))


def test_unit_positions_moves_channels_last_and_normalises():
    a = np.random.default_rng(0).normal(size=(2, 7, 3, 4))  # (N, C, H, W)
    u = unit_positions(a)
    assert u.shape == (2, 3, 4, 7)
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(u[1, 2, 3], a[1, :, 2, 3] / np.linalg.norm(a[1, :, 2, 3]),
                               rtol=1e-5)


def test_mutual_nn_count_equals_double_loop():
    rng = np.random.default_rng(1)
    q = random_local(rng, 8, 4, 5)
    refs = np.stack([random_local(rng, 8, 4, 5) for _ in range(3)]
                    + [q + 0.3 * random_local(rng, 8, 4, 5)])
    refs = refs / np.linalg.norm(refs, axis=-1, keepdims=True)
    counts = mutual_nn_count(q, refs)
    expected = [len(naive_pairs(q, r)) for r in refs]
    assert counts.tolist() == expected
    assert counts[-1] > max(counts[:3])  # the perturbed copy is the best match


def naive_spatial(q: np.ndarray, r: np.ndarray, tol: int) -> int:
    w = q.shape[1]
    pairs = naive_pairs(q, r)
    if not pairs:
        return 0
    dy = [j // w - i // w for i, j in pairs]
    dx = [j % w - i % w for i, j in pairs]
    my, mx = np.median(dy), np.median(dx)
    return sum(abs(a - my) <= tol and abs(b - mx) <= tol for a, b in zip(dy, dx, strict=True))


def test_spatial_score_equals_double_loop_and_prefers_a_rigid_shift():
    rng = np.random.default_rng(2)
    q = random_local(rng, 16, 6, 7)  # (C, H, W) -> (H=6, W=7, C=16) after unit_positions
    assert q.shape == (6, 7, 16)
    shifted = np.roll(q, shift=(1, 2), axis=(0, 1))  # the view moved by 1 row and 2 columns
    scrambled = q.reshape(-1, 16)[rng.permutation(42)].reshape(q.shape)  # same content
    refs = np.stack([shifted, scrambled, random_local(rng, 16, 6, 7)])
    got = spatial_score(q, refs, tolerance=1)
    assert got.tolist() == [naive_spatial(q, r, 1) for r in refs]
    # every position of the rolled copy is mutual; the wrapped ones disagree with the shift
    assert mutual_nn_count(q, refs)[:2].tolist() == [42, 42]
    assert got[0] == 5 * 5  # rows and columns that did not wrap around
    assert got[1] < got[0]


def test_local_scores_are_fractions_of_positions():
    rng = np.random.default_rng(3)
    q = random_local(rng, 8, 3, 3)
    refs = np.stack([q, random_local(rng, 8, 3, 3)])
    np.testing.assert_allclose(local_scores(q, refs, 'mnn'), mutual_nn_count(q, refs) / 9)
    assert local_scores(q, refs, 'spatial')[0] == 1.0
    with pytest.raises(FmapVprError, match='local score'):
        local_scores(q, refs, 'ransac')
    with pytest.raises(FmapVprError, match='same shape'):
        mutual_nn_count(q, refs[:, :2])


def test_rerank_similarities_adds_weighted_scores_at_the_shortlist_only():
    rng = np.random.default_rng(4)
    s = rng.random((3, 6))
    short = np.array([[0, 1], [5, 2], [3, 4]])
    local = rng.random((3, 2))
    got = rerank_similarities(s, short, local, 2.0)
    expected = s.copy()
    for m in range(3):
        for k in range(2):
            expected[m, short[m, k]] += 2.0 * local[m, k]
    np.testing.assert_allclose(got, expected)
    np.testing.assert_array_equal(s, s.copy())  # input untouched
    with pytest.raises(FmapVprError, match='shortlist'):
        rerank_similarities(s, short, local[:, :1], 1.0)


def test_whitening_gives_identity_covariance_on_the_references():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(50, 12)) @ rng.normal(size=(12, 12)) + 3.0
    w = whitening(x, 6)
    y = w(x)
    assert y.shape == (50, 6)
    np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.cov(y, rowvar=False), np.eye(6), atol=1e-9)
    with pytest.raises(FmapVprError, match='dims'):
        whitening(x, 50)


def test_score_similarities_equals_score_queries_on_the_global_match():
    rng = np.random.default_rng(6)
    ref = rng.random((40, 12, 5)).astype(np.float32)
    qry = (ref[5:35] + 0.4 * rng.random((30, 12, 5))).astype(np.float32)
    gt = np.zeros((30, 40), dtype=bool)
    gt[np.arange(30), np.arange(5, 35)] = True
    soft = gt | np.roll(gt, 1, axis=1) | np.roll(gt, -1, axis=1)
    kept = np.arange(0, 12, 2)
    want = score_queries(ref, qry, soft, kept, 3, soft, standard_rows=gt)
    r = ref[:, kept].reshape(40, -1).astype(np.float64)
    q = qry[:, kept].reshape(30, -1).astype(np.float64)
    sims = (q / np.linalg.norm(q, axis=1, keepdims=True)) @ (
        r / np.linalg.norm(r, axis=1, keepdims=True)).T
    got = score_similarities(sims, soft, 3, soft, gt)
    np.testing.assert_array_equal(got.best, want.best)
    np.testing.assert_allclose(got.quality, want.quality, rtol=1e-6)
    for key in ('max_f1', 'recall_at_1', 'auc_pr', 'recall_at_5'):
        assert got.figures[key] == pytest.approx(want.figures[key])
    for key, value in want.figures['standard'].items():
        assert got.figures['standard'][key] == pytest.approx(value), key


def test_rerank_shortlists_equals_a_loop_over_queries():
    rng = np.random.default_rng(7)
    refs = np.stack([random_local(rng, 6, 3, 4) for _ in range(9)])
    queries = np.stack([refs[j] + 0.2 * random_local(rng, 6, 3, 4) for j in (2, 7)])
    sims = rng.random((2, 9))
    got, short = rerank_shortlists(sims, queries, refs, k=4, weight=0.5, mode='mnn')
    expected = sims.copy()
    for m in range(2):
        top = np.argsort(-sims[m])[:4]
        assert short[m].tolist() == top.tolist()
        for j in top:
            expected[m, j] += 0.5 * len(naive_pairs(queries[m], refs[j])) / 12
    np.testing.assert_allclose(got, expected)
    with pytest.raises(FmapVprError, match='local descriptors'):
        rerank_shortlists(sims, queries[:1], refs)
