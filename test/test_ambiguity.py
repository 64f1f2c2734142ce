"""Distinct places in metres, rivals of the best, and a covariance that covers them.

Expectations are independent: suppression by a naive walk over every pair, spreads by
hand, the real ambiguous case (Nordland tunnels) found by brute-force similarities.
"""

import math

import numpy as np
import pytest

from fmap_vpr.ambiguity import assess, normalised_score, rivals
from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import FLOOR, Distinct, PlaceMatch, distinct_top, normalise_distances
from fmap_vpr.place_pose import estimate_pose


def _naive_distinct(scores, k, rows, positions=None, metres=0.0):
    """Every index, best first; taken when far enough from every one taken before."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    taken = []
    for i in order:
        if any(abs(i - j) <= rows for j in taken):
            continue
        if positions is not None and any(
                math.dist(positions[i], positions[j]) <= metres for j in taken):
            continue
        taken.append(i)
    return taken[:k]


def test_distinct_in_metres_equals_the_naive_suppression():
    rng = np.random.default_rng(11)
    n = 300
    # a route 2 m per reference that loops back over its start after 150 references, and
    # stands still for 40 references (more than the window: the pool has to grow)
    x = np.concatenate([np.arange(150) * 2.0, np.arange(150)[::-1] * 2.0 + 0.5])
    x[60:100] = x[60]
    positions = np.column_stack([x, np.zeros(n), np.zeros(n)])
    for k, rows, metres in ((5, 3, 10.0), (7, 5, 25.0), (5, 2, 0.0), (4, 0, 3.0)):
        scores = np.round(rng.random(n), 2)
        spec = Distinct(rows, positions, metres)
        got = distinct_top(scores, k, spec).tolist()
        assert got == _naive_distinct(scores, k, rows, positions, metres)
        if metres:  # a loop: no two candidates at one place, even far apart in rows
            assert all(abs(x[a] - x[b]) > metres for a in got for b in got if a != b)
    # the scores peak over the stop: without metres five "hypotheses" stand on one spot
    scores = np.zeros(n)
    scores[60:100] = 1.0 - np.arange(40) * 1e-3
    scores[200] = 0.5
    assert [x[i] for i in distinct_top(scores, 3, 3)] == [x[60]] * 3
    assert distinct_top(scores, 3, Distinct(3, positions, 5.0)).tolist() == \
        _naive_distinct(scores, 3, 3, positions, 5.0)
    with pytest.raises(FmapVprError):
        Distinct(-1)


def test_the_score_of_a_candidate_follows_from_its_quality():
    """O_i = O_best ** q_i for a candidate after the best: the matcher's own quality."""
    rng = np.random.default_rng(2)
    d = rng.random(200)
    o = normalise_distances(d)
    best = int(np.argmin(d))
    for i in np.argsort(d)[30:40]:  # far from the best in rank
        q = math.log(o[i]) / math.log(o[best])
        assert normalised_score(q) == pytest.approx(o[i], rel=1e-9)
    assert normalised_score(1.0) == pytest.approx(1 - FLOOR)


def _cand(i, q, pos, accepted=False):
    return PlaceMatch(i, 0.9, q, accepted, pos)


def test_rivals_and_their_spread_by_hand():
    best = _cand(10, 0.01, (0.0, 0.0, 0.0), True)
    near = _cand(400, 50.0, (1000.0, 0.0, 0.0))     # 0.999 ** 50 = 0.951 >= 0.9: a rival
    far = _cand(900, 2000.0, (0.0, 500.0, 0.0))     # 0.135: not
    cands = [best, near, far]
    assert [c.reference_index for c in rivals(cands)] == [400]
    assert rivals(cands, min_score=0.96) == []
    assert [c.reference_index for c in rivals(cands, min_score=0.1)] == [400, 900]
    with pytest.raises(FmapVprError):
        rivals(cands, min_score=0.0)
    amb = assess(cands)
    w = 0.999 ** 50
    assert amb.ambiguous and amb.rivals == (400,)
    assert amb.distance_m == pytest.approx(1000.0)
    assert amb.spread[0, 0] == pytest.approx(w * 1000.0 ** 2 / (0.999 + w))
    assert amb.spread[1, 1] == 0 and amb.spread[0, 1] == 0
    assert not assess([best, far]).ambiguous
    assert assess([best]).spread.tolist() == np.zeros((3, 3)).tolist()


def test_the_covariance_covers_every_rival():
    sigma, threshold = 5.0, 0.02
    best = _cand(0, 0.005, (100.0, 50.0, 0.0), True)
    # normalised scores 0.98, 0.94, 0.906 (rivals) and 0.05
    cands = [best, _cand(300, 20.0, (900.0, 50.0, 0.0)), _cand(700, 60.0, (100.0, -700.0, 0.0)),
             _cand(800, 99.0, (-400.0, 450.0, 0.0)), _cand(990, 3000.0, (5000.0, 0.0, 0.0))]
    est = estimate_pose(cands, sigma=sigma, threshold=threshold)
    cov = est.covariance[:2, :2]
    inv = np.linalg.inv(cov)
    for c in cands[1:4]:  # the rivals: within the 95% ellipse (chi2 2 dof: 5.99)
        d = np.subtract(c.position[:2], best.position[:2])
        assert d @ inv @ d <= 5.99
    d = np.subtract(cands[4].position[:2], best.position[:2])
    assert d @ inv @ d > 4 * 5.99  # not a rival: far outside
    alone = estimate_pose([best, cands[4]], sigma=sigma, threshold=threshold)
    scale = (1 + 0.005 / threshold) ** 2
    assert alone.covariance[0, 0] == pytest.approx(sigma ** 2 * scale)


def _covers(estimate, best, points, chi2=5.99):
    """Whether every point lies in the 95% ellipse of the estimate (x, y)."""
    inv = np.linalg.inv(estimate.covariance[:2, :2])
    return all(float(np.subtract(p[:2], best[:2]) @ inv @ np.subtract(p[:2], best[:2])) <= chi2
               for p in points)


def test_real_ambiguous_night_frames_get_a_covariance_over_their_rivals(context, databases,
                                                                       night, night_pooled):
    """Gardens Point at night against 40 day references (2 m apart, 80 m of path).

    Found by measurement (single frames, threshold 0.05): night frame 6 is matched to
    reference 29, 47 m from where it was taken, with the true place (5) a close distinct
    second; frame 8 to 29 too (rival 13); frame 7 right (6), with 29 as its rival. The
    node's place_pose must span the rivals (and so the truth when the best is wrong), and
    the diagnostics say "ambiguous"; ``ambiguous_pose: withhold`` publishes no pose for
    those frames.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, PointCloud2

    from fmap_vpr.database import ReferenceDatabase
    from fmap_vpr.pipeline import PlaceRecognizer
    from fmap_vpr.ros.images import rgb_to_image
    from fmap_vpr.ros.place_match import decode_place_match
    from fmap_vpr.ros.recognition_node import RecognitionNode

    from node_testing import Collector, executor_with, header, spin_until, wait_for
    threshold, window, frames = 0.05, 5, range(5, 13)
    db = ReferenceDatabase.load(databases['map'])
    offline = PlaceRecognizer(db, window, top_k=5, threshold=threshold)
    want = {i: offline.recognise(night_pooled[i]) for i in frames}
    # rivals, literally: distinct candidates with a normalised score 0.999 ** q >= 0.9
    rival_rows = {i: [c.reference_index for c in want[i][1:] if 0.999 ** c.quality >= 0.9]
                  for i in frames}
    ambiguous = {i for i in frames if want[i][0].accepted and rival_rows[i]}
    assert {6, 7, 8} <= ambiguous  # the measured case (it would not test anything otherwise)
    # the best is off by more than the tolerance (2 frames), and a rival is the true place
    wrong = [i for i in ambiguous if abs(want[i][0].reference_index - i) > 2
             and any(abs(r - i) <= 2 for r in rival_rows[i])]
    assert 6 in wrong

    def run(action):
        params = dict(reference_db=str(databases['map']), window=window, top_k=5,
                      threshold=threshold, position_sigma=2.0, sequence_length=0,
                      ambiguous_pose=action, diagnostics_period=0.1)
        node = RecognitionNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()])
        client = Node('client', context=context)
        pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
        matches, poses, diags = Collector(), Collector(), Collector()
        client.create_subscription(PointCloud2, 'place_match', matches, 10)
        client.create_subscription(PoseWithCovarianceStamped, 'place_pose', poses, 20)
        client.create_subscription(DiagnosticArray, '/diagnostics', diags, 10)
        messages = {}
        with executor_with(context, node, client) as ex:
            spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
            for k, i in enumerate(frames):
                pub.publish(rgb_to_image(night[i], header(100.0 + i)))
                got = decode_place_match(wait_for(ex, matches.future(k + 1), what=str(i)))
                assert [h.reference_index for h in got] == \
                    [c.reference_index for c in want[i]]
                if i == 8:  # ambiguous and accepted: the diagnostics say so
                    n = len(diags.messages)
                    spin_until(ex, lambda n=n: len(diags.messages) > n + 1, what='diagnostics')
                    status = diags.messages[-1].status[0]
                    assert 'ambiguous: the last accepted place has' in status.message
            expected = sum(want[i][0].accepted and (action == 'cover' or i not in ambiguous)
                           for i in frames)
            spin_until(ex, lambda: len(poses.messages) >= expected, what='place_pose')
            values = node.diagnostic_status()[2]
            for msg in poses.messages:
                messages[msg.header.stamp.sec - 100] = msg
            node.destroy_node()
            client.destroy_node()
        assert values['ambiguous_accepted'] == len(ambiguous)
        return messages, values

    covered, values = run('cover')
    assert set(covered) == {i for i in frames if want[i][0].accepted}
    assert values['poses_withheld'] == 0
    for i in ambiguous:
        msg = covered[i]
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        est = estimate_pose(want[i], sigma=2.0, threshold=threshold)
        np.testing.assert_allclose(cov[:3, :3], est.covariance[:3, :3], rtol=1e-6)
        best = db.positions[want[i][0].reference_index]
        assert (msg.pose.pose.position.x, msg.pose.pose.position.y) == \
            pytest.approx(tuple(best[:2]))
        # a naive weighted second moment: rivals weighted by 0.999 ** quality
        w = [0.999] + [0.999 ** c.quality for c in want[i][1:] if c.reference_index in
                       rival_rows[i]]
        pts = [best] + [db.positions[r] for r in rival_rows[i]]
        sxx = sum(wk * (p[0] - best[0]) ** 2 for wk, p in zip(w, pts)) / sum(w)
        scale = (1 + want[i][0].quality / threshold) ** 2
        assert cov[0, 0] == pytest.approx((4.0 + sxx) * scale, rel=1e-6)
        assert _covers(est, best, [db.positions[r] for r in rival_rows[i]])
        if i in wrong:  # the true place is inside the 95% ellipse too
            assert _covers(est, best, [db.positions[i]])
    withheld, values = run('withhold')
    assert set(withheld) == {i for i in frames if want[i][0].accepted} - ambiguous
    assert values['poses_withheld'] == len(ambiguous)
