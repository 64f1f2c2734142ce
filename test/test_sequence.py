"""Sequence matching: brute-force references, hand-computed cases, the online life cycle."""

import math
import os
import statistics
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmap_vpr import Matcher
from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import normalise_distances, quality_at
from fmap_vpr.sequence import (
    PATTERN_CACHE,
    PERIOD_HISTORY,
    SequenceMatcher,
    SequenceParams,
    contrast_normalise,
    frame_offsets,
    line_scores,
    match_sequence,
    parse_velocities,
    velocity_patterns,
)


# ------------------------------------------------------------------ brute-force references
def brute_contrast(d, window):
    """Local contrast normalisation written out: mean and sample std per window."""
    n, half = len(d), window // 2
    out = []
    for j in range(n):
        win = d[max(0, j - half):min(n, j + half + 1)]
        mean = sum(win) / len(win)
        sd = statistics.stdev(win) if len(win) > 1 else 0.0
        out.append((d[j] - mean) / sd if sd > 1e-12 else 0.0)
    return out


def brute_velocities(span, v_min, v_max):
    """The distinct integer total advances over ``span`` frames, as exact fractions."""
    if span == 0:
        return [Fraction(0)]
    ms = [m for m in range(0, int(v_max * span) + 2) if v_min * span - 1e-9 <= m
          <= v_max * span + 1e-9]
    return [Fraction(m, span) for m in ms]


def centred(values):
    """A frame's values minus their mean over the references."""
    mean = sum(values) / len(values)
    return [v - mean for v in values]


def brute_line_scores(z_frames, offsets, velocities, num_refs, length=None):
    """Triple loop: end reference x velocity x frame; +inf when a line leaves the refs.

    ``z_frames`` are the centred frames, oldest first; sums are divided by ``length``
    (default: the number of frames).
    """
    length = len(z_frames) if length is None else length
    best = [math.inf] * num_refs
    for j in range(num_refs):
        for v in velocities:
            total, valid = 0.0, True
            for z, f in zip(z_frames, offsets):
                r = j - math.floor(v * f + Fraction(1, 2))
                if r < 0:
                    valid = False
                    break
                total += z[r]
            if valid:
                best[j] = min(best[j], total / length)
    return best


def brute_sequence(distances, length, v_min, v_max, window):
    """Scores of every frame of an undisturbed sequence (stamps 0, 1, 2, ...)."""
    z = [centred(brute_contrast(list(map(float, d)), window)) for d in distances]
    out = []
    for t in range(len(distances)):
        frames = z[max(0, t - length + 1):t + 1]
        offsets = list(range(len(frames) - 1, -1, -1))
        out.append(brute_line_scores(frames, offsets, brute_velocities(offsets[0], v_min,
                                                                       v_max),
                                     len(distances[0]), length))
    return np.array(out)


# ------------------------------------------------------------------ contrast normalisation
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), window=st.integers(2, 14))
def test_contrast_normalisation_matches_brute_force(seed, n, window):
    rng = np.random.default_rng(seed)
    d = rng.random(n) * rng.choice([1e-3, 1.0, 50.0])
    if n > 3 and seed % 3 == 0:
        d[: n // 2] = d[0]  # flat stretches: zero std windows
    got = contrast_normalise(d, window)
    assert got == pytest.approx(brute_contrast(d.tolist(), window), rel=1e-7, abs=1e-7)


def test_contrast_normalisation_hand_computed():
    # window 2 -> references j-1..j+1: [0,1] at the start, [0,1,2], [1,2,3], [2,3] at the end
    d = np.array([0.0, 1.0, 3.0, 3.0])
    # j=0: mean 0.5, sd sqrt(0.5) -> -0.5/0.7071; j=1: mean 4/3, sd sqrt(7/3) ...
    expected = [-0.5 / math.sqrt(0.5), (1 - 4 / 3) / math.sqrt(7 / 3),
                (3 - 7 / 3) / math.sqrt(4 / 3), 0.0]
    assert contrast_normalise(d, 2) == pytest.approx(expected)
    assert contrast_normalise(np.ones(5), 4).tolist() == [0.0] * 5


# ------------------------------------------------------------------ velocities and offsets
def test_velocity_patterns_integer_advances_and_grid():
    p = SequenceParams(length=10)
    # span 9: advances 8, 9, 10 -> v = 8/9, 1, 10/9
    pats = velocity_patterns(np.arange(9, -1, -1), p)
    assert pats[:, 0].tolist() == [8, 9, 10]
    assert pats[1].tolist() == list(range(9, -1, -1))
    assert (pats[:, -1] == 0).all()
    # v_step grid 0.8, 1.0, 1.2 over 4 frames (span 3): round(2.4, 1.6, 0.8) = 2, 2, 1 ...
    grid = velocity_patterns([3, 2, 1, 0], SequenceParams(length=4, v_step=0.2))
    assert grid.tolist() == [[2, 2, 1, 0], [3, 2, 1, 0], [4, 2, 1, 0]]
    # span 3 with 0.8..1.2: only the integer advance 3 (2.4 .. 3.6)
    assert velocity_patterns([3, 2, 1, 0], SequenceParams(length=4)).tolist() == [
        [3, 2, 1, 0]]
    # no integer advance in 1.1..1.2 over span 3 (3.3..3.6): the nearest to the middle
    assert velocity_patterns([3, 2, 1, 0], SequenceParams(length=4, v_min=1.1, v_max=1.2)
                             ).tolist() == [[3, 2, 1, 0]]
    assert velocity_patterns([0], p).tolist() == [[0]]


def test_frame_offsets_from_stamps():
    assert frame_offsets([0.0, 0.1, 0.2, 0.4, 0.5], 0.1).tolist() == [5, 4, 3, 1, 0]
    # jittered stamps round to the nearest frame; duplicates stay one frame apart
    assert frame_offsets([0.0, 0.98, 2.04, 2.04], 1.0).tolist() == [3, 2, 1, 0]
    assert frame_offsets([5.0, 7.0], None).tolist() == [1, 0]


@pytest.mark.parametrize('text, expected', [('0.8,1.2', (0.8, 1.2, None)),
                                            ('0.5, 1.5, 0.25', (0.5, 1.5, 0.25))])
def test_parse_velocities(text, expected):
    assert parse_velocities(text) == expected


def test_bad_parameters():
    for kwargs, msg in (({'length': 0}, 'length'), ({'v_min': 1.3}, 'v_min <= v_max'),
                        ({'v_min': -0.1}, 'v_min'), ({'v_step': 0}, 'step'),
                        ({'contrast_window': 1}, 'contrast window'),
                        ({'contrast_window': -2}, 'contrast window'),
                        ({'frame_period': 0}, 'frame_period'), ({'reset_frames': 0}, 'reset')):
        with pytest.raises(FmapVprError, match=msg):
            SequenceParams(**kwargs)
    for text in ('1', '1,2,3,4', 'a,b'):
        with pytest.raises(FmapVprError, match='bad velocities'):
            parse_velocities(text)
    sm = SequenceMatcher(10, 2, SequenceParams(length=3))
    with pytest.raises(FmapVprError, match='got 9 distances, expected 10'):
        sm.update(np.ones(9), 0)
    with pytest.raises(FmapVprError, match='NaN/inf'):
        sm.update(np.full(10, np.nan), 0)
    with pytest.raises(FmapVprError, match='no Matcher'):
        sm.match(np.ones(4), 0)
    with pytest.raises(FmapVprError, match='matcher has 3 references'):
        SequenceMatcher(10, 2, matcher=Matcher(np.eye(3), 1))


# ------------------------------------------------------------------ line scores
def test_line_scores_hand_computed_slope_1_and_1_2():
    # 4 frames x 6 references, 1 everywhere except the zeros of two true paths:
    #   slope 1 ending at reference 4: frames 0..3 at references 1, 2, 3, 4
    #   slope 1.2 ending at reference 5 (grid 0.8/1.0/1.2): references 5 - (4, 2, 1, 0)
    b = np.ones((4, 6), dtype=np.float32)
    for k, r in enumerate((1, 2, 3, 4)):
        b[k, r] = 0
    pats = velocity_patterns([3, 2, 1, 0], SequenceParams(length=4, v_step=0.2))
    # slope 1 only: end 3 -> refs 0,1,2,3: zeros at frame 1 (ref 2)? no: frame k at 3-(3-k)
    # = k: b[0,0]=1 b[1,1]=1 b[2,2]=1 b[3,3]=1 -> 4; end 4 -> refs 1,2,3,4: all zeros -> 0;
    # end 5 -> refs 2,3,4,5: 4 ones... b[0,2]=1 b[1,3]=1 b[2,4]=1 b[3,5]=1 -> 4
    only_v1 = line_scores(b, [0, 1, 2, 3], pats[1:2])
    assert only_v1.tolist() == [math.inf, math.inf, math.inf, 4, 0, 4]
    # all three velocities: v0.8 offsets (2,2,1,0) fits from end 2, v1.2 (4,2,1,0) from 4.
    # end 2: refs 0,0,1,2 -> b[0,0] b[1,0] b[2,1] b[3,2] = 1+1+1+1 = 4
    # end 3: v0.8 refs 1,1,2,3 -> b[0,1]=0 b[1,1]=1 b[2,2]=1 b[3,3]=1 = 3; v1: 4 -> 3
    # end 4: v1 -> 0
    # end 5: v0.8 refs 3,3,4,5 -> 1+0+... b[0,3]=1 b[1,3]=1 b[2,4]=1 b[3,5]=1 = 4;
    #        v1.2 refs 1,3,4,5 -> b[0,1]=0 b[1,3]=1 b[2,4]=1 b[3,5]=1 = 3 -> 3
    assert line_scores(b, [0, 1, 2, 3], pats).tolist() == [math.inf, math.inf, 4, 3, 0, 3]
    # now the slope 1.2 path instead: zeros at refs 1, 3, 4, 5
    c = np.ones((4, 6), dtype=np.float32)
    for k, r in enumerate((1, 3, 4, 5)):
        c[k, r] = 0
    scores = line_scores(c, [0, 1, 2, 3], pats)
    assert scores[5] == 0 and np.argmin(scores) == 5
    # the ring buffer order: the same frames stored from slot 2 on give the same scores
    ring = np.roll(c, 2, axis=0)
    assert line_scores(ring, [2, 3, 0, 1], pats).tolist() == scores.tolist()


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), frames=st.integers(1, 14), n=st.integers(1, 30),
       length=st.integers(1, 8), window=st.integers(2, 8),
       vel=st.sampled_from([(0.8, 1.2), (1.0, 1.0), (0.5, 2.0), (0.0, 0.3)]))
def test_online_scores_match_brute_force(seed, frames, n, length, window, vel):
    rng = np.random.default_rng(seed)
    d = rng.random((frames, n))
    params = SequenceParams(length=length, v_min=vel[0], v_max=vel[1], contrast_window=window)
    run = match_sequence(d, None, 2, params)
    expected = brute_sequence(d, length, vel[0], vel[1], window)
    # where the whole sequence fits in the references, the online scores are the brute
    # force's (the online matcher shortens the sequence only when nothing fits)
    for t in range(frames):
        used = min(t + 1, length)
        if run.frames_used[t] == used:
            assert run.scores[t] == pytest.approx(expected[t], rel=1e-5, abs=1e-5)
        else:
            assert np.isinf(expected[t]).all() and run.frames_used[t] < used
        finite = np.isfinite(run.scores[t])
        assert run.best[t] == np.flatnonzero(finite)[np.argmin(run.scores[t][finite])]


# ------------------------------------------------------------------ quality and candidates
def test_quality_is_the_single_frame_ratio_of_the_normalised_scores():
    rng = np.random.default_rng(3)
    d = rng.random((12, 80))
    for t in range(12):
        d[t, 30 + t] = 0.0
    sm = SequenceMatcher(80, 4, SequenceParams(length=5))
    for t in range(12):
        res = sm.update(d[t], t, top_k=4, threshold=0.05)
    finite = np.isfinite(res.scores)
    o = np.full(80, 0.001)
    o[finite] = normalise_distances(res.scores[finite])
    assert res.best == 41 and not res.warming_up and res.frames_used == 5
    for c in res.candidates:
        assert c.quality == quality_at(o, c.reference_index, 4)
        assert c.similarity == pytest.approx(1.0 - d[11, c.reference_index])
        assert c.accepted == (c.quality <= 0.05)
    assert [c.reference_index for c in res.candidates] == np.argsort(
        res.scores, kind='stable')[:4].tolist()
    assert res.candidates[0].quality < 0.05


def test_rows_gate_the_ends_of_the_sequence_not_its_buffer():
    # A route driven at refs 30.. and a prior that allows only refs 0..25: the best must be
    # the lowest score among the allowed ends, the quality compares allowed ends only, and
    # the next ungated frame sees the whole sequence again (nothing was dropped from it).
    rng = np.random.default_rng(5)
    d = rng.random((13, 80))
    for t in range(13):
        d[t, 30 + t] = 0.0
    gated, free = (SequenceMatcher(80, 4, SequenceParams(length=5)) for _ in range(2))
    allowed = np.arange(0, 26)
    for t in range(12):
        res = gated.update(d[t], t, top_k=3, threshold=0.05, rows=allowed)
        ref = free.update(d[t], t, top_k=3, threshold=0.05)
    np.testing.assert_array_equal(res.scores, ref.scores)
    finite = np.isfinite(res.scores[allowed])
    expected = allowed[finite][np.argsort(res.scores[allowed][finite], kind='stable')[:3]]
    assert [c.reference_index for c in res.candidates] == expected.tolist()
    o = np.full(80, 0.001)
    ends = allowed[finite]
    o[ends] = normalise_distances(res.scores[ends])
    for c in res.candidates:
        assert c.quality == quality_at(o, c.reference_index, 4)
    assert ref.best == 41 and res.best != 41
    after = gated.update(d[12], 12, top_k=3)
    assert after.best == free.update(d[12], 12, top_k=3).best == 42


def test_invalid_lines_at_the_start_of_the_references():
    # The query drives the reference route from its first reference: frame t at ref t.
    rng = np.random.default_rng(4)
    n, length = 40, 6
    d = rng.random((10, n)) * 0.5 + 0.5
    for t in range(10):
        d[t, t] = 0.0
    sm = SequenceMatcher(n, 3, SequenceParams(length=length))
    for t in range(10):
        res = sm.update(d[t], t)
        span = min(t, length - 1)
        # span frames at the slowest integer advance: ends below it have no valid line
        slowest = math.ceil(0.8 * span - 1e-9)
        assert np.isinf(res.scores[:slowest]).all() and np.isfinite(res.scores[slowest:]).all()
        assert res.best == t
        assert all(c.reference_index >= slowest for c in res.candidates)
        assert math.isfinite(res.quality)
    # at t = 5 the slope-1 line ending at 5 starts exactly at reference 0 (valid), the
    # 1.2 line (advance 6) would start at -1 and is invalid, not clipped to 0.
    pats = velocity_patterns([5, 4, 3, 2, 1, 0], sm.params)
    assert pats[:, 0].tolist() == [4, 5, 6]


def test_fewer_references_than_the_span_uses_the_frames_that_fit():
    d = np.random.default_rng(5).random((8, 4))
    run = match_sequence(d, None, 1, SequenceParams(length=8))
    # 4 references: spans up to 3 fit with advance >= ceil(0.8 * span) <= 3
    assert run.frames_used.tolist() == [1, 2, 3, 4, 4, 4, 4, 4]
    assert run.warming_up.tolist() == [True] * 7 + [False]


# ------------------------------------------------------------------ online life cycle
def true_path_distances(frames, n, start, slope=1.0, seed=0):
    """Noisy distances with a clear minimum at reference start + slope * frame."""
    rng = np.random.default_rng(seed)
    d = rng.random((frames, n)) * 0.4 + 0.6
    for t in range(frames):
        d[t, start + math.floor(slope * t + 0.5)] = 0.3
    return d


def test_warm_up_then_full_sequences():
    d = true_path_distances(8, 60, 10)
    sm = SequenceMatcher(60, 3, SequenceParams(length=4))
    results = [sm.update(d[t], t) for t in range(8)]
    assert [r.frames_used for r in results] == [1, 2, 3, 4, 4, 4, 4, 4]
    assert [r.warming_up for r in results] == [True, True, True, False, False, False, False,
                                               False]
    # frame 0: the contrast-normalised single frame, centred, counted as 1 of 4 frames
    z0 = contrast_normalise(d[0], 10)
    assert results[0].scores == pytest.approx((z0 - z0.mean()) / 4, abs=1e-6)
    assert results[0].best == int(np.argmin(z0)) == 10
    assert [r.best for r in results] == [10 + t for t in range(8)]
    # a warm-up frame never looks surer than the full sequences (missing frames count 0)
    assert results[0].scores.min() > max(r.scores.min() for r in results[3:])
    assert all(r.reset is None for r in results) and sm.reset_count == 0


def test_dropped_frame_keeps_the_line_on_the_right_references():
    # Camera at 10 Hz; the frame at 0.3 s was dropped. Frame at stamp s sees ref 10 + 10 s.
    stamps = [0.0, 0.1, 0.2, 0.4, 0.5]
    n = 50
    rng = np.random.default_rng(6)
    d = rng.random((5, n)) * 0.4 + 0.6
    for k, s in enumerate(stamps):
        d[k, 10 + round(10 * s)] = 0.0
    sm = SequenceMatcher(n, 3, SequenceParams(length=5, v_min=1.0, v_max=1.0))
    for k, s in enumerate(stamps):
        res = sm.update(d[k], s)
    assert sm.frame_period == pytest.approx(0.1)
    assert res.span_frames == 5 and res.frames_used == 5 and res.best == 15
    z = [centred(brute_contrast(d[k].tolist(), 10)) for k in range(5)]
    # the expected line: offsets 5, 4, 3, 1, 0 behind reference 15
    expected = sum(z[k][15 - f] for k, f in enumerate([5, 4, 3, 1, 0])) / 5
    assert res.scores[15] == pytest.approx(expected, rel=1e-5)
    assert res.scores[15] == pytest.approx(np.mean([min(zk) for zk in z]), rel=1e-5)
    # the same frames taken as consecutive (stamps 0..4) miss the path
    naive = match_sequence(d, None, 3, sm.params)
    assert naive.scores[-1][15] > res.scores[15] + 1.0


def test_resets_on_gap_time_reversal_poor_quality_and_request():
    d = true_path_distances(30, 80, 5)
    sm = SequenceMatcher(80, 3, SequenceParams(length=4))
    for t in range(6):
        assert sm.update(d[t], float(t)).reset is None
    # a stamp gap of 5 periods (> length 4) starts a new sequence with this frame
    res = sm.update(d[11], 11.0)
    assert res.reset == 'gap' and res.frames_used == 1 and res.warming_up
    assert sm.buffered == 1 and sm.resets['gap'] == 1
    res = sm.update(d[12], 12.0)
    assert res.reset is None and res.frames_used == 2
    res = sm.update(d[3], 3.0)
    assert res.reset == 'time_backwards' and sm.buffered == 1
    sm.reset()
    assert sm.buffered == 0 and sm.resets['external'] == 1 and sm.reset_count == 3
    # a frame period from the median of the stamp differences is unchanged by the gap
    assert sm.frame_period == 1.0

    # poor quality: pure noise never gives a quality below 1e-6; reset after 3 full frames
    noise = np.random.default_rng(7).random((20, 80))
    params = SequenceParams(length=4, reset_quality=1e-6, reset_frames=3)
    sm = SequenceMatcher(80, 3, params)
    reasons = [sm.update(noise[t], t).reset for t in range(20)]
    # frames 0-2 warm up, 3, 4, 5 are poor -> reset at 5 (the buffer keeps frame 5), then
    # 6, 7 warm up, 8, 9, 10 poor -> reset at 10, ...
    assert [t for t, r in enumerate(reasons) if r] == [5, 10, 15]
    assert set(r for r in reasons if r) == {'poor_quality'} and sm.resets['poor_quality'] == 3
    # a good route never resets with a sensible threshold
    sm = SequenceMatcher(80, 3, SequenceParams(length=4, reset_quality=0.5))
    assert all(sm.update(d[t], t).reset is None for t in range(30))


def test_memory_stays_bounded():
    n, length = 200, 5
    sm = SequenceMatcher(n, 3, SequenceParams(length=length))
    nbytes = sm.buffer_nbytes
    assert nbytes == length * n * 4
    rng = np.random.default_rng(8)
    stamp = 0.0
    for _ in range(300):
        stamp += rng.choice([0.1, 0.2, 0.3, 0.1, 0.1])  # drops give many offset patterns
        sm.update(rng.random(n), stamp)
        assert sm.buffered <= length
    assert sm._buffer.shape == (length, n) and sm.buffer_nbytes == nbytes
    assert len(sm._diffs) <= PERIOD_HISTORY and len(sm._patterns) <= PATTERN_CACHE


def test_offline_batch_equals_online_frame_by_frame():
    rng = np.random.default_rng(9)
    d = true_path_distances(60, 120, 3, slope=1.1, seed=9)
    d[25:35] = rng.random((10, 120))  # off the route for a while
    stamps = np.cumsum(rng.choice([1.0, 1.0, 1.0, 2.0], size=60))
    stamps[40:] += 30  # a long gap
    params = SequenceParams(length=6, v_step=0.05, reset_quality=0.02, reset_frames=2)
    run = match_sequence(d, stamps, 4, params)
    sm = SequenceMatcher(120, 4, params)
    for t in range(60):
        res = sm.update(d[t], stamps[t], top_k=1)
        assert np.array_equal(res.scores, run.scores[t])
        assert (res.best, res.quality) == (run.best[t], run.quality[t])
        assert (res.frames_used, res.warming_up) == (run.frames_used[t], run.warming_up[t])
        assert (res.reset or '') == run.resets[t]
    assert run.reset_counts()['gap'] == 1 and sum(run.reset_counts().values()) >= 1
    s = run.similarity_matrix()
    assert s.shape == (120, 60) and np.isfinite(s).all()
    assert (s.argmax(axis=0) == run.best).all()
    assert run.topk(3)[:, 0].tolist() == run.best.tolist()


def test_contrast_off_sums_the_distances():
    d = np.random.default_rng(12).random((6, 30))
    run = match_sequence(d, None, 2, SequenceParams(length=3, contrast_window=0))
    brute = brute_line_scores([centred(d[k].tolist()) for k in (3, 4, 5)], [2, 1, 0],
                              brute_velocities(2, 0.8, 1.2), 30)
    assert run.scores[5] == pytest.approx(brute, rel=1e-6)
    assert run.frames_used.tolist() == [1, 2, 3, 3, 3, 3]


def test_from_matcher_matches_descriptors():
    rng = np.random.default_rng(10)
    refs = rng.random((70, 16)).astype(np.float32)
    queries = refs[20:32] + rng.normal(0, 0.05, (12, 16)).astype(np.float32)
    matcher = Matcher(refs, 3)
    sm = SequenceMatcher.from_matcher(matcher, SequenceParams(length=5))
    assert sm.window == 3 and sm.num_references == 70
    plain = SequenceMatcher(70, 3, SequenceParams(length=5))
    for t, q in enumerate(queries):
        res = sm.match(q, t)
        other = plain.update(1.0 - matcher.similarities(q).astype(np.float64), t)
        assert np.array_equal(res.scores, other.scores)
    assert res.best == 31


# ------------------------------------------------------------------ real data
def patch_normalised(paths, patch=8):
    """SeqSLAM's front end: grey 64x32 frames, every 8x8 patch to zero mean, unit std."""
    from fmap_vpr.images import read_image
    grey = np.stack([read_image(p).mean(axis=2) for p in paths])
    m, h, w = grey.shape
    blocks = grey.reshape(m, h // patch, patch, w // patch, patch)
    mean = blocks.mean(axis=(2, 4), keepdims=True)
    sd = blocks.std(axis=(2, 4), keepdims=True) + 1e-6
    return ((blocks - mean) / sd).reshape(m, -1)


@pytest.mark.slow
def test_sequences_improve_recall_on_nordland_summer_to_winter(shared_datasets):
    """Real seasonal change: the paper's Nordland protocol (test 1500:2500, +-10 frames).

    Descriptors are SeqSLAM's patch-normalised pixels (fast and network-free; the CNN
    figures are in docs/method.md). Measured (paper protocol R@1 / max F1, standard
    single-match AUC): single frame 0.145 / 0.253 / 0.037; sequences of 5 frames
    0.625 / 0.769 / 0.597; of 10 frames 0.828 / 0.906 / 0.825.
    """
    from fmap_vpr.images import list_images
    from fmap_vpr.metrics import standard_pr, summarise
    root = shared_datasets / 'nordland_tiny'
    refs = patch_normalised(list_images(root / 'summer'))
    frames = np.arange(1500, 2500)
    queries = patch_normalised(list_images(root / 'winter')[1500:2500])
    gt = np.abs(frames[:, None] - np.arange(len(refs))[None, :]) <= 10
    similarity = Matcher(refs, 10).similarity_matrix(queries)  # (refs, queries)
    distances = 1.0 - similarity.T.astype(np.float64)
    best = distances.argmin(axis=1)
    quality = [quality_at(normalise_distances(d), b, 10) for d, b in zip(distances, best)]
    single = summarise(quality, best, gt)
    run = match_sequence(distances, frames, 10, SequenceParams(length=10))
    seq = summarise(run.quality, run.best, gt)
    assert 0.05 < single['recall_at_1'] < 0.3
    assert seq['recall_at_1'] > max(2 * single['recall_at_1'], single['recall_at_1'] + 0.4)
    assert seq['max_f1'] > single['max_f1'] + 0.3
    # the field's metrics on S = -scores: best-match AUC improves as much
    auc_single = standard_pr(similarity, gt.T, matching='single').auc
    auc_seq = standard_pr(run.similarity_matrix(), gt.T, matching='single').auc
    assert auc_seq > auc_single + 0.3


def test_recognizer_feeds_a_sequence_matcher_like_a_node():
    """The node's path: pooled query -> PlaceRecognizer similarities -> SequenceMatcher."""
    from fmap_vpr.database import ReferenceDatabase
    from fmap_vpr.mask import FeatureMask
    from fmap_vpr.pipeline import PlaceRecognizer
    rng = np.random.default_rng(11)
    pooled = rng.random((60, 8, 5)).astype(np.float32)
    db = ReferenceDatabase(pooled, {'backbone': 'mobilenet_v2', 'layer': 'features.7'},
                           stamps=1000.0 + 0.5 * np.arange(60), indices=np.arange(60) + 7,
                           positions=np.column_stack([np.arange(60.0), np.zeros(60)]))
    recognizer = PlaceRecognizer(db, 3, top_k=3)
    built_in = PlaceRecognizer(db, 3, top_k=3, sequence=SequenceParams(length=4))
    sm = SequenceMatcher(len(db), recognizer.window, SequenceParams(length=4))
    for t in range(8):
        query = pooled[20 + t] + rng.normal(0, 0.05, (8, 5)).astype(np.float32)
        sims = recognizer.similarities(query)
        assert sims.shape == (60,) and np.argmax(sims) == recognizer.match(query)[0]
        res = sm.update(1.0 - sims, 0.1 * t, top_k=3, threshold=recognizer.threshold,
                        distinct=recognizer.window)
        frame = built_in.recognise_frame(query, 0.1 * t)
        assert frame.sequence.warming_up == (t < 3)
        assert [c.reference_index for c in frame.candidates] == [
            c.reference_index for c in res.candidates]
        assert [c.quality for c in frame.candidates] == [c.quality for c in res.candidates]
    located = recognizer.annotate(res.candidates)
    assert located[0].reference_index == 27 and located[0].position == (27.0, 0.0, 0.0)
    assert (located[0].reference_stamp, located[0].reference_frame) == (1013.5, 34)
    assert frame.candidates[0] == located[0]
    assert recognizer.recognise(query)[0].position == (27.0, 0.0, 0.0)
    assert recognizer.recognise_frame(query, 1.0).sequence is None  # single frame
    built_in.set_mask(FeatureMask('mobilenet_v2', 'features.7', 8, np.arange(4)))
    assert built_in.sequence.buffered == 0  # a new mask starts a new sequence
    # a new mask changes every distance: the node resets the sequence
    recognizer.set_mask(FeatureMask('mobilenet_v2', 'features.7', 8, np.arange(4)))
    sm.reset()
    assert sm.buffered == 0 and sm.resets['external'] == 1


def test_sequence_params_from_the_nodes_parameters():
    """What the recognition node and `fmap-vpr experiment` build from the same parameters."""
    from fmap_vpr.ros.experiment import ExperimentConfig
    cfg = ExperimentConfig.from_yaml(os.path.join(os.path.dirname(__file__), '..', 'config',
                                                  'gardens_point.yaml'))
    assert 'sequence_length' not in cfg.recognition  # so the node's default rule
    assert SequenceParams.from_parameters(cfg.recognition) == SequenceParams()
    assert SequenceParams.from_parameters({'sequence_length': 0}) is None
    got = SequenceParams.from_parameters({
        'sequence_length': 5, 'sequence_v_min': 0.5, 'sequence_v_max': 1.5,
        'sequence_v_step': 0.0, 'contrast_window': 0, 'sequence_frame_period': 0.2,
        'sequence_max_gap_frames': 0.0, 'sequence_reset_quality': 0.3,
        'sequence_reset_frames': 0})
    assert got == SequenceParams(length=5, v_min=0.5, v_max=1.5, contrast_window=0,
                                 frame_period=0.2, reset_quality=0.3)
