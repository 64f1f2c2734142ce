"""Search gated by a position prior, and the window within one session."""

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry

from fmap_vpr.database import ReferenceDatabase, append_session
from fmap_vpr.matching import Matcher, cosine_distances, normalise_distances
from fmap_vpr.pipeline import PlaceRecognizer, flatten_descriptors
from fmap_vpr.prior import PositionPrior, PriorGate
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.recognition_node import RecognitionNode

from node_testing import executor_with, header, recognition_client, spin_until

WINDOW = 3


def _naive(refs, query, rows, segments, window):
    """Best row and quality over ``rows`` only, the window clipped at segment changes."""
    o = normalise_distances(cosine_distances(query, refs[rows]))
    best = int(np.argmax(o))
    seg = np.asarray(segments)
    first = best
    while first > 0 and seg[first - 1] == seg[best]:
        first -= 1
    end = best + 1
    while end < len(rows) and seg[end] == seg[best]:
        end += 1
    lo, hi = max(first, best - window), min(end, best + window + 1)
    outside = [o[j] for j in range(len(rows)) if j < lo or j >= hi]
    competitor = max(outside) if outside else 0.001
    return int(rows[best]), float(np.log(o[best]) / np.log(competitor))


def test_restricted_search_equals_a_naive_search_over_the_rows(databases, night_pooled):
    db = ReferenceDatabase.load(databases['map'])
    rec = PlaceRecognizer(db, WINDOW, top_k=3)
    refs = flatten_descriptors(db.descriptors, np.arange(db.num_maps))
    rows = np.array([2, 3, 4, 5, 6, 7, 20, 21, 22, 23])   # two stretches
    segments = [0] * 6 + [1] * 4
    for q in night_pooled[:10]:
        query = flatten_descriptors(q[None], np.arange(db.num_maps))[0]
        best, quality = _naive(refs, query, rows, segments, WINDOW)
        got = rec.recognise(q, rows)
        assert got[0].reference_index == best
        assert got[0].quality == pytest.approx(quality, rel=1e-5)  # float32 store
        assert {c.reference_index for c in got} <= set(rows.tolist())
        assert got[0].position == tuple(db.positions[best])


def test_the_window_never_spans_two_sessions(databases, night_pooled):
    db = ReferenceDatabase.load(databases['map'])
    # A second run whose first reference is the first run's row 38 (the place before its
    # last one), then rows 0..30.
    order = [38, *range(31)]
    second = ReferenceDatabase(db.descriptors[order], db.metadata, db.stamps[order] + 1e3,
                               db.indices[order], db.positions[order], db.position_frame)
    both = append_session(db, second, 'second')
    refs = flatten_descriptors(both.descriptors, np.arange(both.num_maps))
    matcher = Matcher(refs, WINDOW, segments=both.session_ids())
    rows = np.arange(len(both))
    for q in night_pooled:
        query = flatten_descriptors(q[None], np.arange(both.num_maps))[0]
        assert matcher.match(query) == pytest.approx(
            _naive(refs, query, rows, both.session_ids(), WINDOW), rel=1e-5)
    # The query of the first run's last place: row 40 (the other run's, of place 38) is not
    # a neighbour of row 39 and competes; a window across the sessions would hide it.
    best, quality = matcher.match(refs[39])
    plain_best, plain_quality = Matcher(refs, WINDOW).match(refs[39])
    assert best == plain_best == 39
    assert quality == pytest.approx(_naive(refs, refs[39], rows, both.session_ids(),
                                           WINDOW)[1], rel=1e-5)
    assert plain_quality < quality
    # distinct in rows only, the same place of the two runs is two candidates ...
    cands = PlaceRecognizer(both, WINDOW, distinct_m=0).recognise(both.descriptors[39])
    assert [c.session for c in cands] == [int(c.reference_index >= len(db)) for c in cands]
    assert {c.session for c in cands} == {0, 1}
    # ... in metres (the default for metric positions) one: no two candidates 20 m apart
    cands = PlaceRecognizer(both, WINDOW).recognise(both.descriptors[39])
    points = np.array([c.position for c in cands])
    assert all(np.linalg.norm(a - b) > 20.0 for i, a in enumerate(points)
               for b in points[i + 1:])


def test_prior_gate_says_why_it_searches_globally():
    positions = np.column_stack([np.arange(100.0) * 2, np.zeros(100), np.zeros(100)])
    gate = PriorGate(positions, radius=10.0, sigma=0.0, timeout=0.5, max_radius=40.0)
    assert gate.rows(None, 1.0) == (None, 'global: no prior received')
    prior = PositionPrior(10.0, np.array([50.0, 3.0, 0.0]))
    rows, reason = gate.rows(prior, 10.2)
    assert rows.tolist() == list(range(21, 30)) and reason.startswith('gated: 9 references')
    assert gate.rows(prior, 11.0)[1].startswith('global: the prior is 1.00 s from the frame')
    far = PositionPrior(10.0, np.array([50.0, 300.0, 0.0]))
    assert 'no reference within 10.0 m' in gate.rows(far, 10.0)[1]
    by_sigma = PriorGate(positions, radius=10.0, sigma=3.0, timeout=0.5, max_radius=40.0)
    sure = PositionPrior(10.0, np.array([50.0, 0.0, 0.0]), np.diag([4.0, 1.0]))
    rows, reason = by_sigma.rows(sure, 10.0)
    assert rows.tolist() == [22, 23, 24, 25, 26, 27, 28] and '3 sigma' in reason
    unsure = PositionPrior(10.0, np.array([50.0, 0.0, 0.0]), np.diag([400.0, 1.0]))
    assert by_sigma.rows(unsure, 10.0)[1].startswith('global: the prior is too uncertain')


def _params(db, **extra):
    from rclpy.parameter import Parameter
    values = {'reference_db': str(db), 'wait_for_mask': False, 'top_k': 5, 'window': WINDOW,
              'prior_topic': '/prior', 'prior_radius': 9.0, 'prior_timeout': 0.5,
              'num_threads': 1, **extra}
    return [Parameter(k, value=v) for k, v in values.items()]


@pytest.mark.parametrize('kind', ['odometry', 'pose_cov'])
def test_node_searches_near_the_prior_and_globally_without_one(kind, context, databases,
                                                               night):
    from rclpy.qos import QoSProfile

    from fmap_vpr.ros.images import rgb_to_image
    db = ReferenceDatabase.load(databases['map'])
    # single frames: the same image three times gives the same global candidates (the
    # sequence rule would decide the third on a partial sequence)
    node = RecognitionNode(context=context, parameter_overrides=_params(
        databases['map'], prior_type=kind, sequence_length=0))
    client, image_pub, _, matches = recognition_client(context)
    msg_type = Odometry if kind == 'odometry' else PoseWithCovarianceStamped
    prior_pub = client.create_publisher(msg_type, '/prior', QoSProfile(depth=10))
    with executor_with(context, node, client) as executor:
        spin_until(executor, lambda: image_pub.get_subscription_count() > 0
                   and prior_pub.get_subscription_count() > 0)
        # No prior yet: a global search.
        image_pub.publish(rgb_to_image(night[5], header(100.0)))
        spin_until(executor, lambda: len(matches.messages) >= 1, timeout=60)
        assert node.diagnostic_status()[2]['prior'] == 'global: no prior received'
        # A prior at reference 30 (x 60, y 15): only references within 9 m are searched.
        prior = msg_type(header=header(100.9, 'map'))
        prior.pose.pose.position.x, prior.pose.pose.position.y = 60.0, 15.0
        prior_pub.publish(prior)
        spin_until(executor, lambda: node._prior.counts['priors_in'] >= 1)
        image_pub.publish(rgb_to_image(night[5], header(101.0)))
        spin_until(executor, lambda: len(matches.messages) >= 2, timeout=60)
        near = np.linalg.norm(db.positions[:, :2] - [60.0, 15.0], axis=1) <= 9.0
        got = decode_place_match(matches.messages[1])
        assert {c.reference_index for c in got} <= set(np.flatnonzero(near).tolist())
        status = node.diagnostic_status()[2]
        assert status['prior'].startswith(f'gated: {int(near.sum())} references within 9.0 m')
        # The same prior for a frame 2 s later is stale: global again, and said so.
        image_pub.publish(rgb_to_image(night[5], header(103.0)))
        spin_until(executor, lambda: len(matches.messages) >= 3, timeout=60)
        assert node.diagnostic_status()[2]['prior'].startswith('global: the prior is 2.10 s')
        assert [h.reference_index for h in decode_place_match(matches.messages[2])] == \
            [h.reference_index for h in decode_place_match(matches.messages[0])]
        status = node.diagnostic_status()[2]
        assert (status['frames_gated'], status['frames_global']) == (1, 2)
