"""The self-chosen acceptance threshold and the decision rule, on real Gardens Point frames.

Expectations are computed independently: the threshold by a literal re-statement of the
estimate, the node's decisions by the offline run of the same recogniser.
"""

import math

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from fmap_vpr.acceptance import (
    Acceptance,
    ThresholdChoice,
    choose_on_track,
    choose_threshold,
    composed_sequence_distances,
    ground_truth_reach,
    wilson_bound,
)
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import DecisionSettings, run_decisions
from fmap_vpr.errors import FmapVprError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer, attach_acceptance, calibrate_against_database
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.mask_msg import mask_to_msg, msg_to_mask
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.recognition_node import RecognitionNode
from fmap_vpr.sequence import SequenceParams

from node_testing import Collector, executor_with, header, spin_until, wait_for


def _naive_choice(genuine, right, impostors, target, z=1.0):
    """The estimate written out per candidate threshold (no sorting tricks)."""
    genuine, right = np.asarray(genuine, float), np.asarray(right, bool)
    wrong = list(np.concatenate([np.asarray(impostors, float), genuine[~right]]))
    return _naive_loosest(sorted(genuine[right]), genuine, right, wrong, [1.0] * len(wrong),
                          target, z)


def _naive_loosest(candidates, genuine, right, wrong, weight, target, z=1.0):
    """The largest candidate whose estimate (weighted wrong matches) reaches ``target``."""
    c = (right.sum() + 1) / (right.size + 2)

    def wilson(p, n, zz):
        centre = p + zz * zz / (2 * n)
        half = abs(zz) * math.sqrt(p * (1 - p) / n + zz * zz / (4 * n * n))
        return min(1.0, max(0.0, (centre + math.copysign(half, zz)) / (1 + zz * zz / n)))
    best = 0.0
    for t in candidates:
        g = np.mean(genuine[right] <= t)
        i = sum(w for q, w in zip(wrong, weight, strict=True) if q <= t) / max(1, len(wrong))
        gl, ih = wilson(g, right.sum(), -z), wilson(i, max(1, len(wrong)), z)
        if c * gl / (c * gl + (1 - c) * ih) >= target:
            best = t
    return best


def test_threshold_is_the_largest_that_reaches_the_target():
    rng = np.random.default_rng(3)
    genuine = np.concatenate([rng.uniform(0.001, 0.02, 45), rng.uniform(0.05, 0.5, 5)])
    right = np.r_[np.ones(45, bool), np.zeros(5, bool)]
    impostors = rng.uniform(0.03, 0.9, 300)
    for target in (0.9, 0.99, 0.999):
        choice = choose_threshold(genuine, right, impostors, target)
        assert choice.threshold == pytest.approx(_naive_choice(genuine, right, impostors,
                                                               target))
        if choice.threshold:
            assert choice.estimated_precision >= target
    # impostors surer than every right match: nothing can be accepted at 0.99
    none = choose_threshold(genuine, right, np.full(300, 1e-4), 0.99)
    assert none.threshold == 0.0 and none.estimated_recall == 0.0
    with pytest.raises(FmapVprError):
        choose_threshold(genuine, right, impostors, 1.0)


def _naive_on_track(genuine, right, offset, impostors, references, k, target):
    """The on-track estimate written out: each wrong match counted with its chance to land.

    The track ``k`` frames after the accepted place (taken ``k`` references behind the true
    row) spans 2 references behind it to ceil(1.2 k) + 2 ahead; written out per k below.
    """
    ahead = {1: 4, 2: 5, 3: 6}[k]  # ceil(1.2), ceil(2.4), ceil(3.6) + 2
    width = ahead + 2 + 1
    genuine, right = np.asarray(genuine, float), np.asarray(right, bool)
    wrong, weight = list(impostors), [width / references] * len(impostors)
    for q, r, o in zip(genuine, right, offset, strict=True):
        if not r:
            wrong.append(q)
            weight.append(1.0 if -2 <= o + k <= ahead else width / references)
    candidates = sorted(set(genuine[right]) | set(wrong))  # any quality seen
    return _naive_loosest(candidates, genuine, right, wrong, weight, target)


def test_on_track_threshold_against_a_naive_estimate():
    rng = np.random.default_rng(5)
    genuine = np.concatenate([rng.uniform(0.001, 0.05, 80), rng.uniform(0.01, 0.3, 12)])
    right = np.r_[np.ones(80, bool), np.zeros(12, bool)]
    # wrong sequences: half land just beyond the tolerance (on the track), half far away
    offset = np.r_[rng.integers(-2, 3, 80), [3, -3, 3, 3, -4, 3], [40, -60, 90, 25, -33, 70]]
    impostors = rng.uniform(0.005, 0.9, 300)
    for target in (0.99, 0.995, 0.999):
        strict = choose_threshold(genuine, right, impostors, target).threshold
        got = choose_on_track(genuine, right, offset, impostors, 500, 1.2, 3, strict, target)
        assert got.region == (7, 8, 9) and len(got.thresholds) == 3
        for k in (1, 2, 3):
            naive = _naive_on_track(genuine, right, offset, impostors, 500, k, target)
            assert got.thresholds[k - 1] == pytest.approx(max(naive, strict))
            assert got.thresholds[k - 1] >= strict
    # at 0.999 the wrong sequences on the track bind, tighter as the track widens
    assert got.thresholds[0] > got.thresholds[1] > got.thresholds[2] > strict
    assert got.thresholds[0] < impostors.max()
    strict = choose_threshold(genuine, right, impostors, 0.99).threshold
    got = choose_on_track(genuine, right, offset, impostors, 500, 1.2, 3, strict, 0.99)
    assert got.wrong_on_track == (5, 6, 6)  # 3, -3, 3, 3, 3 land at k = 1; -4 from k = 2
    # the wrong sequences on the track decide it: with them gone it is looser
    off = offset.copy()
    off[80:86] = 100
    assert choose_on_track(genuine, right, off, impostors, 500, 1.2, 1, strict).thresholds[0] \
        >= got.thresholds[0]
    # a track as wide as the database checks nothing: it accepts the right sequences the
    # ordinary threshold accepts (it may reach up to just below the next right one)
    whole = choose_on_track(genuine, right, offset, impostors, 7, 1.2, 1, 0.0, 0.99)
    every = choose_threshold(genuine, right, impostors, 0.99).threshold
    right_q = np.sort(genuine[right])
    assert whole.thresholds[0] >= every
    assert np.sum(right_q <= whole.thresholds[0]) == np.sum(right_q <= every)
    with pytest.raises(FmapVprError, match='offset'):
        choose_on_track(genuine, right, offset[:-1], impostors, 500, 1.2, 1, strict)


def test_wilson_bound_and_ground_truth_reach():
    assert wilson_bound(0.0, 100, 1.0) == pytest.approx((0.005 + 0.005) / 1.01)
    assert wilson_bound(0.5, 100, -1.0) < 0.5 < wilson_bound(0.5, 100, 1.0)
    truth = np.zeros((2, 10), bool)
    truth[0, 3:6], truth[1, [7]] = True, True
    assert ground_truth_reach(truth, [4, 7]) == 1
    truth[1, 9] = True
    assert ground_truth_reach(truth, [4, 7]) == 2


def test_composed_sequence_puts_each_pair_on_the_line():
    d = np.arange(40, dtype=float).reshape(2, 20) % 7  # two pairs, rows 5 and 12
    rows = np.array([5, 12])
    seq = composed_sequence_distances(d, rows, 1, np.array([1, 0, 1]), 3)
    # newest frame is pair 1 unshifted; one frame back is pair 0 moved from row 5 to 11
    assert np.array_equal(seq[2], d[1])
    assert seq[1, 11] == d[0, 5] and seq[1, 10] == d[0, 4]
    assert seq[0, 10] == d[1, 12]  # two back: pair 1 moved from 12 to 10


@pytest.fixture(scope='module')
def calibrated(databases, night_pooled):
    """A mask calibrated on night 0..14 against day_right 0..39, with its acceptance."""
    db = ReferenceDatabase.load(databases['route'])
    frames = np.arange(15)
    mask = calibrate_against_database(night_pooled[frames], frames, db, exclusion=5)
    acceptance = attach_acceptance(mask, db, night_pooled[frames], frames, window=5,
                                   tolerance=2, sequence=SequenceParams(length=5))
    return db, mask, acceptance


def test_acceptance_travels_in_the_mask_file_and_message(calibrated, tmp_path):
    _, mask, acceptance = calibrated
    assert acceptance.single.genuine == 15 and acceptance.sequence is not None
    assert 0.0 <= acceptance.single.threshold < 1.0
    for path in (tmp_path / 'm.yaml', tmp_path / 'm.json'):
        mask.save(path)
        assert Acceptance.from_dict(FeatureMask.load(path).params['acceptance']) == acceptance
    assert Acceptance.from_dict(msg_to_mask(mask_to_msg(mask)).params['acceptance']) \
        == acceptance
    broken = mask_to_msg(mask)
    broken.layout.dim[-1].label = 'acceptance {"single": 3'
    with pytest.raises(FmapVprError, match='acceptance'):
        msg_to_mask(broken)


def test_decision_settings_resolve():
    acceptance = Acceptance(0.99, 5, ThresholdChoice('single', 0.01, 0.99, 0.995, 0.4, 50,
                                                     49, 300),
                            ThresholdChoice('sequence', 0.02, 0.99, 0.995, 0.8, 90, 88, 300))
    calibrated = DecisionSettings.resolve('sequence', acceptance)
    assert (calibrated.threshold, calibrated.single_threshold, calibrated.source) == \
        (0.02, 0.01, 'calibrated')
    fixed = DecisionSettings.resolve('single', acceptance, 0.3)
    assert (fixed.threshold, fixed.source) == (0.3, 'fixed')
    assert DecisionSettings.resolve('single', None).source == 'none'
    with pytest.raises(FmapVprError):
        DecisionSettings('sideways', 0.1, 0.1, 'fixed')


def test_sequence_rule_falls_back_to_single_frames_while_warming_up(calibrated,
                                                                     night_pooled):
    from fmap_vpr.sequence import SequenceMatcher
    db, mask, _ = calibrated
    params = SequenceParams(length=5)
    settings = DecisionSettings('sequence', 0.05, 0.05, 'fixed')
    recognizer = PlaceRecognizer(db, 5, mask=mask, top_k=3, sequence=params,
                                 decision=settings)
    single = PlaceRecognizer(db, 5, mask=mask, top_k=3, threshold=0.05)
    run = run_decisions(recognizer, night_pooled[15:30], np.arange(15, 30.0))
    # the first 2 frames on their own, from the third on the (partial) sequence
    assert run.basis == ['single'] * 2 + ['sequence'] * 13
    for i in range(2):  # those frames are exactly the single-frame decision
        want = single.recognise(night_pooled[15 + i])[0]
        assert (run.best[i], run.accepted[i]) == (want.reference_index, want.accepted)
    # the partial sequences are the sequence matcher's own, fed the same frames
    online = SequenceMatcher.from_matcher(single.matcher, params)
    sequence_best = []
    for i in range(5):
        res = online.match(single.describe_query(night_pooled[15 + i]), 15.0 + i, 3, 0.05, 5)
        assert res.warming_up == (i < 4)
        sequence_best.append(res.best)
        if i >= 2:
            assert (run.best[i], run.quality[i]) == pytest.approx((res.best, res.quality))
    # accepted = quality within the threshold and the best continues the previous frame's
    # sequence best (advance -2..4 references per frame for velocities 0.8..1.2), and a
    # best off the track of the accepted places (more than 2 behind the newest or more
    # than 1.2 per frame + 2 ahead of it) holds 5 frames or the frame alone accepts there
    place = next(((run.best[i], 15.0 + i) for i in (1, 0) if run.accepted[i]), None)
    claim, held_back = 0, 0
    for i in range(2, 15):
        advance = run.best[i] - (sequence_best[1] if i == 2 else run.best[i - 1])
        rule = run.quality[i] <= 0.05 and -2 <= advance <= 4
        best, stamp = run.best[i], 15.0 + i
        on_track = place is None or -2 <= best - place[0] <= math.ceil(
            1.2 * (stamp - place[1])) + 2
        if rule and not on_track:
            claim += 1
            alone = single.recognise(night_pooled[15 + i])[0]
            agreed = alone.accepted and abs(alone.reference_index - best) <= 5
            held_back += not (claim >= 5 or agreed)
            rule = claim >= 5 or agreed
        elif not rule:
            claim = 0
        if rule:
            place, claim = (best, stamp), 0
        assert run.accepted[i] == rule, i
    assert held_back  # this stretch has a claim the check holds back
    assert not run.accepted[run.quality > 0.05].any()
    # a second run starts fresh (warm-up again), so it repeats the first exactly
    again = run_decisions(recognizer, night_pooled[15:30], np.arange(15, 30.0))
    assert np.array_equal(again.best, run.best) and again.basis == run.basis


def test_node_accepts_with_the_masks_threshold_as_offline(context, databases, calibrated,
                                                          night, night_pooled, tmp_path):
    db, mask, acceptance = calibrated
    mask.save(tmp_path / 'mask.yaml')
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in dict(
            reference_db=str(databases['route']), mask_file=str(tmp_path / 'mask.yaml'),
            window=5, top_k=3, sequence_length=5, sequence_frame_period=1.0).items()])
    offline = PlaceRecognizer(db, 5, mask=mask, top_k=3,
                              sequence=SequenceParams(length=5, frame_period=1.0),
                              decision=DecisionSettings.resolve('sequence', acceptance))
    want = run_decisions(offline, night_pooled[15:30], np.arange(15, 30.0))
    client = Node('client', context=context)
    pub = client.create_publisher(type(rgb_to_image(night[0], header(0.0))), 'image',
                                  qos_profile_sensor_data)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 20)
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        for k, i in enumerate(range(15, 30)):
            pub.publish(rgb_to_image(night[i], header(float(i))))
            got = decode_place_match(wait_for(ex, matches.future(k + 1), what=f'match {i}'))
            assert got[0].reference_index == want.best[k]
            assert got[0].quality == pytest.approx(want.quality[k], rel=1e-4, abs=1e-6)
            assert got[0].accepted == want.accepted[k]
        _, _, values = node.diagnostic_status()
    assert values['threshold_source'] == 'calibrated'
    assert values['threshold'] == pytest.approx(acceptance.sequence.threshold)
    # which threshold decided: the node's count per threshold is the offline run's
    assert acceptance.on_track is not None
    assert values['on_track_threshold'] == pytest.approx(acceptance.on_track.thresholds[0])
    assert values['decided_by'] == want.decided_by[-1]
    for by in ('single', 'sequence', 'on_track'):
        assert values[f'accepted_by_{by}'] == sum(
            a and d == by for a, d in zip(want.accepted, want.decided_by, strict=True))


def _naive_distinct(scores, k, radius):
    """Greedy suppression written out: sort everything, walk down."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    taken = []
    for i in order:
        if all(abs(i - j) > radius for j in taken):
            taken.append(i)
    return taken[:k]


def test_distinct_top_equals_the_naive_suppression():
    from fmap_vpr.matching import distinct_top
    rng = np.random.default_rng(5)
    for n, k, radius in ((50, 5, 3), (200, 7, 10), (12, 5, 4), (30, 3, 0)):
        scores = np.round(rng.random(n), 2)  # ties too
        assert distinct_top(scores, k, radius).tolist() == _naive_distinct(scores, k, radius)


def test_hypotheses_on_real_frames_are_distinct_places(databases, night_pooled):
    db = ReferenceDatabase.load(databases['route'])
    window = 5
    single = PlaceRecognizer(db, window, top_k=4)
    sequence = PlaceRecognizer(db, window, top_k=4, sequence=SequenceParams(length=5),
                               decision=DecisionSettings('sequence', 0.05, 0.05, 'fixed'))
    for i in range(10, 30):
        sims = single.similarities(night_pooled[i])
        cands = single.recognise(night_pooled[i])
        got = [c.reference_index for c in cands]
        assert got == _naive_distinct(sims, 4, window)
        assert got[0] == single.match(night_pooled[i])[0]
        assert all(abs(a - b) > window for a in got for b in got if a != b)
        frame = sequence.recognise_frame(night_pooled[i], float(i))
        refs = [c.reference_index for c in frame.candidates]
        assert all(abs(a - b) > window for a in refs for b in refs if a != b)
        if frame.basis == 'sequence':  # each candidate the best of its neighbourhood
            scores = -frame.sequence.scores
            assert refs == _naive_distinct(np.where(np.isfinite(scores), scores, -np.inf),
                                           4, window)


def _naive_single_impostors(matcher, references, queries, true_rows, exclusion, limit):
    """The impostors as first written: one exact scan per probe, the own block cut out."""
    rows = np.unique(np.linspace(0, len(matcher) - 1, min(limit, len(matcher))).round()
                     .astype(int))
    probes = [(references[j], j) for j in rows] + list(zip(queries, true_rows))
    out = []
    for x, centre in probes:
        s = matcher.similarities(x)
        rest = np.delete(s, np.arange(max(0, centre - exclusion),
                                      min(s.size, centre + exclusion + 1)))
        d = 1.0 - rest.astype(float)
        o = (d.max() - d) / (d.max() - d.min()) - 0.001
        o = np.where(o >= 0.1, o, 0.001)
        best = int(np.argmax(o))
        outside = np.delete(o, np.arange(max(0, best - matcher.window),
                                         min(o.size, best + matcher.window + 1)))
        out.append(np.log(o[best]) / np.log(max(outside.max(initial=0.001), 0.001)))
    return np.asarray(out)


def test_acceptance_of_a_memory_mapped_map_streams_and_equals_the_in_memory_one(
        calibrated, databases, night_pooled, monkeypatch):
    """Mapped: no masked copy, a few queries per pass; the choice is the in-memory one."""
    from fmap_vpr import acceptance as acc
    from fmap_vpr import pipeline
    from fmap_vpr.matching import StreamedRows
    from fmap_vpr.pooling import flatten_descriptors

    db, mask, in_memory = calibrated
    mapped = ReferenceDatabase.load(databases['route'], mmap=True)
    assert mapped.memory_mapped
    frames = np.arange(15)
    again = FeatureMask(mask.backbone, mask.layer, mask.num_maps, mask.kept,
                        database_fingerprint=mask.database_fingerprint)
    real_flatten = pipeline.flatten_descriptors

    def no_masked_copy(pooled, kept=None, values=5):
        if np.ndim(pooled) == 3 and len(pooled) == len(db):
            raise AssertionError('the masked references were materialised')
        return real_flatten(pooled, kept, values)

    with monkeypatch.context() as patch:
        patch.setattr(pipeline, 'flatten_descriptors', no_masked_copy)
        patch.setattr(acc, 'SIMILARITY_BLOCK_BYTES', 7 * 4 * len(db))  # 7 queries a pass
        assert isinstance(pipeline.exact_matcher(mapped, mask.kept, 5).rows, StreamedRows)
        streamed = attach_acceptance(again, mapped, night_pooled[frames], frames, window=5,
                                     tolerance=2, sequence=SequenceParams(length=5))
    assert streamed == in_memory
    # The impostors are those of one exact scan per probe (the first form, written out).
    refs = flatten_descriptors(db.descriptors, mask.kept)
    queries = flatten_descriptors(night_pooled[frames], mask.kept)
    matcher = pipeline.exact_matcher(db, mask.kept, 5)
    want = _naive_single_impostors(matcher, refs, queries, frames, 5, 300)
    # float32 similarities: O near 1 amplifies their rounding in log(O) (1e-7 -> 1e-3)
    np.testing.assert_allclose(acc.single_impostors(matcher, refs, queries, frames, 5), want,
                               rtol=5e-3)
    assert in_memory.single.impostors == want.size + (in_memory.single.genuine
                                                      - in_memory.single.genuine_right)
