"""Sequence matching over an approximate index against the exhaustive sequence matcher.

Real Nordland frames (the test network): 400 summer places, then blends of them as the
scale benchmark makes them (4000 references), and 120 consecutive winter frames driving the
same stretch. The exhaustive :class:`SequenceMatcher` (every reference scored) is the
independent reference; per-frame costs at 100k references come from
``benchmarks/sequence_index.py``, not from tests.
"""

import numpy as np
import pytest

from fmap_vpr.errors import FmapVprError
from fmap_vpr.index import IndexParams
from fmap_vpr.matching import Matcher
from fmap_vpr.sequence import (
    SequenceMatcher,
    SequenceParams,
    match_sequence,
    match_sequence_descriptors,
)
from fmap_vpr.sequence_index import GATE_EXACT, IndexedSequenceMatcher, spread_rows

from node_testing import nordland_map

REAL = 400
REFERENCES = 4000
WINDOW = 10
FIRST, FRAMES = 100, 120  # winter frames 100..219 drive summer places 100..219
pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def nordland(shared_datasets, extractor, tmp_path_factory):
    """(references (4000, D): 400 real summer first, winter queries (120, D) in order)."""
    return nordland_map(shared_datasets, extractor, REAL, slice(FIRST, FIRST + FRAMES),
                        REFERENCES, tmp_path_factory.mktemp('seq_index'))


def feed(exhaustive, indexed, queries, rows=None, distinct=None, threshold=0.02):
    """Both matchers' results, frame by frame."""
    out = []
    for i, q in enumerate(queries):
        out.append((exhaustive.match(q, float(i), 5, threshold, distinct, rows),
                    indexed.match(q, float(i), 5, threshold, distinct, rows)))
    return out


@pytest.mark.parametrize('contrast', [10, 0])
def test_equal_to_the_exhaustive_matcher_when_the_shortlist_covers_every_reference(
        nordland, contrast):
    refs, queries = nordland[0][:REAL], nordland[1][:40]
    params = SequenceParams(length=10, contrast_window=contrast)
    everything = IndexParams(shortlist=REAL, far=1)
    indexed = SequenceMatcher.from_matcher(
        Matcher(refs, WINDOW, index='ivf', index_params=everything), params)
    assert isinstance(indexed, IndexedSequenceMatcher)
    exhaustive = SequenceMatcher.from_matcher(Matcher(refs, WINDOW, index='exact'), params)
    for a, b in feed(exhaustive, indexed, queries, distinct=WINDOW):
        assert [c.reference_index for c in b.candidates] == \
            [c.reference_index for c in a.candidates]
        for ca, cb in zip(a.candidates, b.candidates, strict=True):
            assert cb.quality == pytest.approx(ca.quality, rel=1e-4)
            assert cb.similarity == pytest.approx(ca.similarity, abs=1e-6)
            assert cb.accepted == ca.accepted
        assert (b.frames_used, b.span_frames, b.warming_up) == \
            (a.frames_used, a.span_frames, a.warming_up)
        # The scores differ by the per-frame centring only: a constant per frame.
        fin = np.isfinite(a.scores)
        assert np.array_equal(fin, np.isfinite(b.scores))
        shift = (b.scores[fin] - a.scores[fin]).astype(np.float64)
        assert np.ptp(shift) < 1e-4


def test_high_agreement_with_the_exhaustive_matcher_on_a_real_section(nordland):
    refs, queries = nordland[0][:REAL], nordland[1]  # the real places only
    params = SequenceParams()
    matcher = Matcher(refs, WINDOW, index='ivf')  # the default settings: 64 of 400
    indexed = SequenceMatcher.from_matcher(matcher, params)
    exhaustive = SequenceMatcher.from_matcher(Matcher(refs, WINDOW, index='exact'), params)
    pairs = [(a, b) for a, b in feed(exhaustive, indexed, queries) if not a.warming_up]
    same = np.array([a.best == b.best for a, b in pairs])
    assert same.mean() >= 0.95
    qa = np.array([a.quality for a, _ in pairs])
    qb = np.array([b.quality for _, b in pairs])
    threshold = float(np.median(qa))  # accepts half of the exhaustive run's frames
    assert ((qa <= threshold) == (qb <= threshold)).mean() >= 0.9
    # Where both accept, they accept the same place.
    both = (qa <= threshold) & (qb <= threshold)
    assert all(a.best == b.best for (a, b), ok in zip(pairs, both, strict=True) if ok)


def test_a_prior_gate_gives_the_exhaustive_gated_result(nordland):
    refs, queries = nordland
    params = SequenceParams()
    indexed = SequenceMatcher.from_matcher(Matcher(refs, WINDOW, index='ivf'), params)
    exhaustive = SequenceMatcher.from_matcher(Matcher(refs, WINDOW, index='exact'), params)
    gate = np.arange(150, 260)  # the prior around the true stretch (and beyond its end)
    assert gate.size <= GATE_EXACT
    for a, b in feed(exhaustive, indexed, queries, rows=gate):
        assert b.best == a.best
        assert gate[0] <= b.best <= gate[-1] or not np.isfinite(a.scores[gate]).any()
        assert b.quality == pytest.approx(a.quality, rel=1e-3)  # float32 sums there


def test_offline_run_through_the_index_is_the_online_one(nordland):
    refs, queries = nordland[0], nordland[1][:30]
    matcher = Matcher(refs, WINDOW, index='ivf')
    run = match_sequence_descriptors(matcher, queries)
    online = SequenceMatcher.from_matcher(matcher)
    for i, q in enumerate(queries):
        res = online.match(q, float(i))
        assert (res.best, res.quality) == (run.best[i], run.quality[i])
    # Without an index it is match_sequence of the exact distances.
    exact = Matcher(refs, WINDOW, index='exact')
    plain = match_sequence(1.0 - exact.batch_similarities(queries)[1].astype(np.float64),
                           None, WINDOW)
    through = match_sequence_descriptors(exact, queries)
    assert np.array_equal(plain.best, through.best)
    assert np.allclose(plain.quality, through.quality, rtol=1e-2)  # batch vs one-query products


def test_full_distance_vectors_are_refused(nordland):
    # The exact scan keeps the exhaustive matcher (auto: the exact scan for this small map).
    assert type(SequenceMatcher.from_matcher(Matcher(nordland[0], WINDOW))) is SequenceMatcher
    indexed = SequenceMatcher.from_matcher(Matcher(nordland[0], WINDOW, index='ivf'))
    with pytest.raises(FmapVprError, match='descriptors'):
        indexed.update(np.zeros(REFERENCES), 0.0)
    with pytest.raises(FmapVprError, match='approximate index'):
        IndexedSequenceMatcher(Matcher(nordland[0], WINDOW, index='exact'))


def test_evaluation_with_the_index_scores_the_sequence_through_it(nordland):
    from fmap_vpr.evaluation import score_queries

    refs, queries = nordland[0][:REAL], nordland[1][:40]
    pooled = (refs.astype(np.float32).reshape(REAL, -1, 5),
              queries.reshape(len(queries), -1, 5))
    gt = np.abs(np.arange(len(queries))[:, None] + FIRST - np.arange(REAL)[None, :]) <= WINDOW
    exact = score_queries(*pooled, gt, None, WINDOW, sequence=SequenceParams(), index='exact')
    indexed = score_queries(*pooled, gt, None, WINDOW, sequence=SequenceParams(), index='ivf')
    online = match_sequence_descriptors(Matcher(refs, WINDOW, index='ivf'), queries)
    assert np.array_equal(indexed.best, online.best)
    assert np.allclose(indexed.quality, online.quality, rtol=1e-2)
    # The standard metrics come from the exhaustive sequence scores in both.
    assert indexed.figures['standard'] == exact.figures['standard']
    assert (indexed.best == exact.best).mean() >= 0.9


def test_the_exact_similarities_are_those_of_the_naive_form(nordland):
    """The shipped exact similarities (rows read per frame, chunked products, rows looked up
    in place) give every frame the same best, accepted decision and quality as the naive
    form (one float32 block, a gathered copy per frame, merged and sorted)."""
    from benchmarks.sequence_threads import NaiveFill

    refs, queries = nordland
    matcher = Matcher(refs, WINDOW, index='ivf')
    out = feed(NaiveFill(matcher, SequenceParams()),
               IndexedSequenceMatcher(matcher, SequenceParams()), queries[:60])
    for naive, blocked in out:
        assert blocked.best == naive.best
        assert blocked.candidates[0].accepted == naive.candidates[0].accepted
        assert blocked.quality == naive.quality
    assert len(out) == 60 and any(n.candidates[0].accepted for n, _ in out)


def test_spread_rows_is_the_unique_of_every_offset_row():
    """Runs of offsets (merged intervals) and scattered ones (unique) against np.unique."""
    rng = np.random.default_rng(3)
    for _ in range(2000):
        n = int(rng.integers(1, 300))
        rows = np.unique(rng.integers(0, n, int(rng.integers(0, 40))))
        if rng.random() < 0.5:
            first = int(rng.integers(-20, 5))
            offsets = np.arange(first, first + int(rng.integers(1, 12)))
        else:
            offsets = rng.integers(-15, 15, int(rng.integers(1, 6)))
        want = np.unique((rows[:, None] + offsets[None, :]).ravel())
        want = want[(want >= 0) & (want < n)]
        assert np.array_equal(spread_rows(rows, offsets, n), want)
