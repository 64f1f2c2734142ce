import numpy as np
import pytest

from fmap_vpr.acceptance import RULE_SEQUENCE, choose_acceptance
from fmap_vpr.database import ReferenceDatabase, append_session
from fmap_vpr.decisions import DecisionSettings
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.evaluation import score_queries, score_similarities
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import Matcher
from fmap_vpr.pipeline import PlaceRecognizer, attach_acceptance
from fmap_vpr.rerank import (
    LocalRows,
    RerankingMatcher,
    RerankSettings,
    local_scores,
    mask_rerank,
    mutual_nn_count,
    node_rerank,
    rerank_shortlists,
    rerank_similarities,
    resolve_rerank,
    spatial_score,
    unit_positions,
    whitening,
)
from fmap_vpr.sequence import SequenceMatcher, SequenceParams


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


# ----------------------------------------------------------- re-ranking in the product
def naive_quality(s: np.ndarray, best: int, window: int) -> float:
    """method.md section 3 on given similarities, written out (no fmap_vpr.matching)."""
    d = [1.0 - float(x) for x in s]
    hi, lo = max(d), min(d)
    o = [(hi - x) / (hi - lo) - 0.001 for x in d]
    o = [x if x >= 0.1 else 0.001 for x in o]
    outside = [o[k] for k in range(len(o)) if abs(k - best) > window] or [0.001]
    return float(np.log(o[best]) / np.log(max(outside)))


@pytest.fixture
def small_map():
    """30 references: global (30, 8, 5) and local (30, 3, 4, 6) descriptors, 4 queries."""
    rng = np.random.default_rng(11)
    ref = rng.random((30, 8, 5)).astype(np.float32)
    ref_local = np.stack([random_local(rng, 6, 3, 4) for _ in range(30)]).astype(np.float16)
    rows = [4, 11, 17, 25]
    qry = (ref[rows] + 0.5 * rng.random((4, 8, 5))).astype(np.float32)
    noisy = ref_local[rows].astype(np.float32) + 0.6 * rng.normal(size=(4, 3, 4, 6))
    q_local = (noisy / np.linalg.norm(noisy, axis=-1, keepdims=True)).astype(np.float16)
    return ref, ref_local, qry, q_local


def test_reranking_matcher_equals_a_naive_loop(small_map):
    ref, ref_local, qry, q_local = small_map
    settings = RerankSettings('layer', k=5, weight=0.5, mode='spatial')
    matcher = RerankingMatcher(Matcher(ref.reshape(30, -1), 2), ref_local, settings)
    r = ref.reshape(30, -1).astype(np.float64)
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    for m in range(4):
        q = qry[m].ravel().astype(np.float64)
        s = r @ (q / np.linalg.norm(q))
        expected = s.copy()
        for j in np.argsort(-s, kind='stable')[:5]:
            expected[j] += 0.5 * naive_spatial(q_local[m].astype(np.float32),
                                               ref_local[j].astype(np.float32), 1) / 12
        row = RerankingMatcher.query_row(qry[m].ravel(), q_local[m])
        got = matcher.similarities(row)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
        best = int(np.argmax(expected))
        top = matcher.candidates(row, 1)[0]
        assert top.reference_index == best
        assert top.quality == pytest.approx(naive_quality(expected, best, 2), rel=1e-4)
        assert matcher.match(row) == (top.reference_index, top.quality)
    rows = RerankingMatcher.reference_rows(qry.reshape(4, -1), q_local)
    best, quality = matcher.match_batch(rows)
    assert [matcher.match(x) for x in rows] == list(zip(best.tolist(), quality.tolist()))


def test_reranking_with_weight_zero_gives_the_matchers_candidates(small_map):
    ref, ref_local, qry, q_local = small_map
    plain = Matcher(ref.reshape(30, -1), 2)
    zero = RerankingMatcher(plain, ref_local, RerankSettings('layer', weight=0.0))
    for m in range(4):
        want = plain.candidates(qry[m].ravel(), 4, 0.5, distinct=3)
        got = zero.candidates(RerankingMatcher.query_row(qry[m].ravel(), q_local[m]), 4, 0.5,
                              distinct=3)
        assert [c.reference_index for c in got] == [c.reference_index for c in want]
        for g, w in zip(got, want):
            assert g.quality == pytest.approx(w.quality, rel=1e-4)
            assert g.accepted == w.accepted
    with pytest.raises(FmapVprError, match='exact search'):
        RerankingMatcher(Matcher(ref.reshape(30, -1), 2, index='ivf'), ref_local,
                         RerankSettings('layer'))


def test_a_database_stores_and_checks_its_local_descriptors(small_map, tmp_path):
    ref, ref_local, _, _ = small_map
    plain = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'})
    plain.save(tmp_path / 'old.npz')
    old = ReferenceDatabase.load(tmp_path / 'old.npz')  # as every database written before
    assert old.local is None and old.local_layer == '' and 'local' not in old.metadata
    db = plain.with_local(ref_local, 'l2')
    assert db.fingerprint == plain.fingerprint  # the same references
    db.save(tmp_path / 'db.npz')
    back = ReferenceDatabase.load(tmp_path / 'db.npz')
    assert back.local.dtype == np.float16 and back.local_layer == 'l2'
    np.testing.assert_array_equal(back.local, ref_local)
    assert back.metadata['local'] == {'layer': 'l2', 'shape': [3, 4, 6], 'dtype': 'float16'}
    assert back.for_layer('l').local is back.local
    back.check_local('l2')
    with pytest.raises(DatabaseMismatchError, match='l2.*extractor gives l9'):
        back.check_local('l9')
    with pytest.raises(DatabaseMismatchError, match='build-db --local'):
        old.check_local('l2')
    with pytest.raises(FmapVprError, match=r'\(30, 3, 4, 6\)'):
        ReferenceDatabase(ref, dict(back.metadata), local=ref_local[:, :2])
    with pytest.raises(DatabaseMismatchError, match='local descriptors'):
        append_session(back, old, 'second')
    both = append_session(back, db, 'second')
    assert both.local.shape == (60, 3, 4, 6)


def test_a_recogniser_that_reranks_needs_local_descriptors_and_fitting_masks(small_map):
    ref, ref_local, qry, q_local = small_map
    plain = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'})
    settings = RerankSettings('l2')
    with pytest.raises(DatabaseMismatchError, match='no local descriptors'):
        PlaceRecognizer(plain, 2, rerank=settings)
    db = plain.with_local(ref_local, 'l2')
    with pytest.raises(DatabaseMismatchError, match='extractor gives l3'):
        PlaceRecognizer(db, 2, rerank=RerankSettings('l3'))
    rec = PlaceRecognizer(db, 2, rerank=settings)
    with pytest.raises(FmapVprError, match='local descriptors'):
        rec.recognise(qry[0])
    matcher = RerankingMatcher(Matcher(ref.reshape(30, -1), 2), ref_local, settings)
    row = RerankingMatcher.query_row(qry[1].ravel(), q_local[1])
    assert [(c.reference_index, c.quality) for c in rec.recognise(qry[1], local=q_local[1])] \
        == [(c.reference_index, c.quality) for c in matcher.candidates(row, 5, 0.1, 2)]
    # thresholds calibrated on plain similarities do not serve re-ranked ones, nor back
    mask = FeatureMask('b', 'l', 8, np.arange(8), np.zeros(8, dtype=int),
                       {'acceptance': {'single': {}}})
    with pytest.raises(DatabaseMismatchError, match='plain similarities'):
        rec.set_mask(mask)
    mask.params['acceptance']['rerank'] = settings.as_dict()
    rec.set_mask(mask)
    with pytest.raises(DatabaseMismatchError, match='re-ranked with l2'):
        PlaceRecognizer(db, 2, mask=mask)


def test_resolve_rerank_modes(small_map):
    ref, ref_local, _, _ = small_map
    plain = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'})
    db = plain.with_local(ref_local, 'l2')
    assert resolve_rerank('never', db)[0] is None
    settings, said = resolve_rerank('auto', plain)
    assert settings is None and 'build-db --local' in said
    assert resolve_rerank('auto', db)[0] == resolve_rerank('always', db)[0] == RerankSettings('l2')
    with pytest.raises(DatabaseMismatchError, match='no local descriptors'):
        resolve_rerank('always', plain)
    with pytest.raises(FmapVprError, match='rerank must be one of'):
        resolve_rerank('on', db)
    assert RerankSettings.from_dict(RerankSettings('l2', 3, 1.5, 'mnn').as_dict()) == \
        RerankSettings('l2', 3, 1.5, 'mnn')
    with pytest.raises(FmapVprError, match='weight'):
        RerankSettings('l2', weight=-1.0)


def test_auto_rerank_matches_without_on_an_approximate_index(small_map):
    ref, ref_local, _, _ = small_map
    db = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'}).with_local(ref_local, 'l2')
    settings, said = resolve_rerank('auto', db, approximate=True)
    assert settings is None and 'approximate index' in said
    with pytest.raises(DatabaseMismatchError, match='exact search'):
        resolve_rerank('always', db, approximate=True)
    # what a node with parameters rerank and index does (calibrate, the experiment)
    assert node_rerank('auto', db)[0] == RerankSettings('l2')  # index auto: a small map
    settings, said = node_rerank('auto', db, 'ivf')
    assert settings is None and 'approximate index' in said
    with pytest.raises(DatabaseMismatchError, match='exact search'):
        node_rerank('always', db, 'ivf')


def test_auto_rerank_matches_filter_early_match_late_masks_plainly(small_map):
    """The one rule both nodes, the experiment and calibrate ask: a Filter Early, Match
    Late mask matches plainly under auto, whatever the database stores; always keeps the
    settings (the recogniser refuses such a mask) and never stays off."""
    ref, ref_local, _, _ = small_map
    plain = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'})
    db = plain.with_local(ref_local, 'l2')
    settings, said = node_rerank('auto', db, feml=True)
    assert settings is None
    assert said == 're-ranking: off with Filter Early, Match Late masks (rerank auto)'
    assert node_rerank('auto', db, feml=False) == node_rerank('auto', db)
    assert node_rerank('auto', db)[0] == RerankSettings('l2')
    assert node_rerank('always', db, feml=True)[0] == RerankSettings('l2')
    assert node_rerank('never', db, feml=True) == node_rerank('never', db)
    # nothing to turn off: the database's own line stays
    assert node_rerank('auto', plain, feml=True) == node_rerank('auto', plain)
    assert node_rerank('auto', db, 'ivf', feml=True) == node_rerank('auto', db, 'ivf')
    # per mask, over what the node chose at start-up (the recognition node)
    on = RerankSettings('l2')
    assert mask_rerank('auto', on, True) == (None, said)
    assert mask_rerank('auto', on, False) == (on, '')
    assert mask_rerank('always', on, True) == (on, '')
    assert mask_rerank('auto', None, True) == (None, '')


def test_build_db_local_auto_stores_them_where_a_node_reranks(monkeypatch, capsys):
    import argparse

    from fmap_vpr.cli import database as cli_db
    from fmap_vpr.index import AUTO_EXACT_MAX_VALUES

    exact_max = AUTO_EXACT_MAX_VALUES // (672 * 5)  # default network: 672 maps x 5 values
    args = dict(local='auto', backbone='efficientnet_lite0', layer=None, layers=None,
                feml_mask=None, append=False, ray=None, images='refs', bag=None,
                pooling=None)
    for count, want in ((12, '_blocks.9'), (exact_max, '_blocks.9'), (exact_max + 1, None)):
        monkeypatch.setattr(cli_db, 'list_images', lambda _folder, n=count: [0] * n)
        assert cli_db._local_layer(argparse.Namespace(**args)) == want, count
    out = capsys.readouterr().out.splitlines()
    assert out == [f'--local auto: {exact_max + 1} images are a map for the approximate index, '
                   'where nodes do not re-rank: no local descriptors stored']
    for other, why in ((dict(backbone='mobilenet_v2'),
                        'mobilenet_v2 (auto stores those of efficientnet_lite0)'),
                       (dict(layers=['conv2']), '--layers'), (dict(ray='local'), '--ray'),
                       (dict(feml_mask='m.yaml'),
                        '--feml-mask (re-ranking works with plain masks)'),
                       (dict(local='none'), None)):
        assert cli_db._local_layer(argparse.Namespace(**{**args, **other})) is None
        said = capsys.readouterr().out.splitlines()
        assert said == ([] if why is None else
                        [f'--local auto: no local descriptors stored with {why}']), other
    assert cli_db._local_layer(argparse.Namespace(**{**args, 'local': 'conv3'})) == \
        '_blocks.11._act0'  # resolved, as a teach run's
    # --append: the map's own choice (as mapping_node continuing a map), a layer checked
    db = ReferenceDatabase(np.zeros((2, 4, 5), np.float32), {'backbone': 'efficientnet_lite0',
                                                             'layer': '_blocks.15'})
    stored = db.with_local(np.zeros((2, 1, 1, 3), np.float16), '_blocks.4')
    for existing, want in ((db, None), (stored, '_blocks.4')):
        assert cli_db._local_layer(argparse.Namespace(**args), existing) == want
        assert cli_db._local_layer(argparse.Namespace(**{**args, 'layers': ['x']}),
                                   existing) == want
    with pytest.raises(DatabaseMismatchError, match='of _blocks.4, the new session of no'):
        cli_db._local_layer(argparse.Namespace(**{**args, 'local': 'none'}), stored)
    assert capsys.readouterr().out == ''


def test_a_recogniser_that_reranks_single_frames_matches_sequences_on_plain_similarities(
        small_map):
    ref, ref_local, qry, q_local = small_map
    db = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'}).with_local(ref_local, 'l2')
    settings = RerankSettings('l2')
    params = SequenceParams(length=3, contrast_window=0)
    rule = DecisionSettings(RULE_SEQUENCE, 0.9, 0.9, 'fixed')
    rec = PlaceRecognizer(db, 2, sequence=params, decision=rule, rerank=settings)
    reranking = RerankingMatcher(Matcher(ref.reshape(30, -1), 2), ref_local, settings)
    # the independent sequence: plain cosine distances of the flattened descriptors
    r = ref.reshape(30, -1).astype(np.float64)
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    naive = SequenceMatcher(30, 2, params)
    for m in range(4):
        q = qry[m].ravel().astype(np.float64)
        want = naive.update(1.0 - r @ (q / np.linalg.norm(q)), float(m), top_k=5,
                            threshold=0.9, distinct=2)
        got = rec.recognise_frame(qry[m], float(m), local=q_local[m])
        assert got.sequence.best == want.best
        assert got.sequence.quality == pytest.approx(want.quality, rel=1e-4)
        if got.basis == 'single':  # the warm-up's single frames are re-ranked
            row = RerankingMatcher.query_row(qry[m].ravel(), q_local[m])
            expected = reranking.candidates(row, 5, 0.9, 2)
            assert [(c.reference_index, c.quality) for c in got.candidates] == \
                [(c.reference_index, c.quality) for c in expected]
        else:
            assert [c.reference_index for c in got.candidates] == \
                [c.reference_index for c in want.candidates]
    assert rec.recognise_frame(qry[0], 4.0, local=q_local[0]).basis == 'sequence'


def test_reranked_acceptance_chooses_the_sequence_threshold_on_plain_similarities(small_map):
    ref, ref_local, _, _ = small_map
    rng = np.random.default_rng(5)
    rows = np.arange(8, 22)
    pooled = (ref[rows] + 0.3 * rng.random((rows.size, 8, 5))).astype(np.float32)
    noisy = ref_local[rows].astype(np.float32) + 0.4 * rng.normal(size=(rows.size, 3, 4, 6))
    local = (noisy / np.linalg.norm(noisy, axis=-1, keepdims=True)).astype(np.float16)
    db = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'}).with_local(ref_local, 'l2')
    settings, params = RerankSettings('l2', k=5), SequenceParams(length=4)

    def mask():
        return FeatureMask('b', 'l', 8, np.arange(8), np.zeros(8, dtype=int), {})

    kw = dict(window=2, tolerance=1, sequence=params)
    plain, reranked = mask(), mask()
    attach_acceptance(plain, db, pooled, rows, **kw)
    attach_acceptance(reranked, db, pooled, rows, rerank=settings, query_local=local, **kw)
    got, off = reranked.params['acceptance'], plain.params['acceptance']
    assert got['sequence'] == off['sequence'] and got['sequence'] is not None
    # the single-frame threshold: the re-ranked calibration's, on its own
    matcher = RerankingMatcher(Matcher(ref.reshape(30, -1), 2), ref_local, settings)
    queries = RerankingMatcher.reference_rows(pooled.reshape(rows.size, -1), local)
    alone = choose_acceptance(matcher, LocalRows(ref.reshape(30, -1), ref_local), queries,
                              rows, tolerance=1, exclusion=2)
    assert got['single'] == alone.single.as_dict()
    qualities = [matcher.match(q)[1] for q in queries]
    if got['single']['threshold'] > 0:  # one of the re-ranked qualities
        assert min(abs(q - got['single']['threshold']) for q in qualities) < 1e-9


def test_the_sequence_rule_reranks_only_the_frames_whose_decision_needs_it():
    # A route driven forward (places 0..19), then a jump to 30..39: the warm-up frames and
    # the single-frame check of the relocalisation claim need re-ranked single frames; the
    # steady state on the track does not. The decisions equal a recogniser that re-ranks
    # every frame (eagerly, its result unused).
    rng = np.random.default_rng(3)
    ref = rng.random((40, 8, 5)).astype(np.float32)
    ref_local = np.stack([random_local(rng, 6, 3, 4) for _ in range(40)]).astype(np.float16)
    places = list(range(20)) + list(range(30, 40))
    qry = (ref[places] + 0.05 * rng.random((len(places), 8, 5))).astype(np.float32)
    q_local = ref_local[places]
    db = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'}).with_local(ref_local, 'l2')
    params = SequenceParams(length=3, contrast_window=0)
    rule = DecisionSettings(RULE_SEQUENCE, 0.9, 0.9, 'fixed')

    def recogniser():
        return PlaceRecognizer(db, 2, sequence=params, decision=rule,
                               rerank=RerankSettings('l2', k=5))

    lazy, eager = recogniser(), recogniser()
    calls = []
    inner = lazy.matcher.batch_similarities

    def counted(rows):
        calls.append(len(rows))
        return inner(rows)

    lazy.matcher.batch_similarities = counted
    reranked_at, bases = [], []
    for m in range(len(places)):
        before = len(calls)
        got = lazy.recognise_frame(qry[m], float(m), local=q_local[m])
        eager.recognise(qry[m], threshold=0.9, local=q_local[m])  # computed, not used
        want = eager.recognise_frame(qry[m], float(m), local=q_local[m])
        assert got.basis == want.basis
        assert [(c.reference_index, c.quality, c.accepted) for c in got.candidates] == \
            [(c.reference_index, c.quality, c.accepted) for c in want.candidates], m
        reranked_at += [m] * (len(calls) - before)
        bases.append(got.basis)
    warm_up = [m for m, b in enumerate(bases) if b == 'single']
    assert warm_up == [0, 1]  # single frames until the sequence holds 3
    forward = [m for m in reranked_at if m < 20]
    assert forward == warm_up  # on the track: plain sequences only
    after = [m for m in reranked_at if m >= 20]
    assert 1 <= len(after) <= 5 and len(set(after)) == len(after)  # the claim's checks
    assert all(c == 1 for c in calls)  # one frame each time


def test_evaluate_rerank_auto_is_off_where_the_nodes_match_plainly(small_map, capsys):
    import argparse

    from fmap_vpr.cli.evaluation import _evaluate_rerank

    ref, _, _, _ = small_map
    db = ReferenceDatabase(ref, {'backbone': 'b', 'layer': 'l'})
    args = dict(rerank='auto', backbone='efficientnet_lite0', index='exact', rerank_k=10,
                rerank_weight=0.5, rerank_score='spatial')
    assert _evaluate_rerank(argparse.Namespace(**args), None, db) == RerankSettings('_blocks.9')
    assert _evaluate_rerank(argparse.Namespace(**{**args, 'rerank': 'off'}), None, db) is None
    for other, said in ((dict(backbone='mobilenet_v2'), 're-ranks efficientnet_lite0'),
                        (dict(index='ivf'), 'approximate index')):
        assert _evaluate_rerank(argparse.Namespace(**{**args, **other}), None, db) is None
        assert said in capsys.readouterr().out
