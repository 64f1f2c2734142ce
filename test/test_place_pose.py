"""place_pose: covariance from the rivals' spread and the quality; headings; offsets."""

import math

import numpy as np
import pytest

from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import PlaceMatch
from fmap_vpr.place_pose import UNKNOWN_VARIANCE, estimate_pose, track_headings


def _cands(points, qualities, accepted=None):
    accepted = accepted or [True] * len(points)
    return [PlaceMatch(i, 0.9, q, a, (float(x), float(y), 0.0))
            for i, ((x, y), q, a) in enumerate(zip(points, qualities, accepted))]


def test_a_far_rival_is_less_certain_than_near_rivals():
    # distinct candidates after the best: quality = log O_i / log O_best (>= 1)
    near = _cands([(100, 50), (142, 50), (98, 91)], [0.02, 5.0, 8.0])
    split = _cands([(100, 50), (142, 50), (2100, 50)], [0.02, 5.0, 8.0])
    a = estimate_pose(near, sigma=5.0, threshold=0.1)
    b = estimate_pose(split, sigma=5.0, threshold=0.1)
    scale = (1 + 0.02 / 0.1) ** 2
    w1, w2 = 0.999 ** 5, 0.999 ** 8  # the rivals' normalised scores; the best's is 0.999
    total = 0.999 + w1 + w2
    # hand-computed: weighted second moment around the best (100, 50)
    assert a.covariance[0, 0] == pytest.approx((25 + (w1 * 42 ** 2 + w2 * 4) / total) * scale)
    assert a.covariance[1, 1] == pytest.approx((25 + w2 * 41 ** 2 / total) * scale)
    assert a.covariance[0, 1] == pytest.approx(w2 * -2 * 41 / total * scale)
    assert b.covariance[0, 0] == pytest.approx(
        (25 + (w1 * 42 ** 2 + w2 * 2000 ** 2) / total) * scale)
    assert b.covariance[0, 0] > 1000 * a.covariance[0, 0]
    assert a.position == (100.0, 50.0, 0.0) and a.yaw is None
    assert a.covariance[5, 5] == UNKNOWN_VARIANCE


def test_covariance_grows_with_the_quality_and_ignores_places_that_are_no_rivals():
    # 5000 m away but with quality 200: normalised score 0.999 ** 200 = 0.82 < 0.9
    confident = estimate_pose(_cands([(0, 0), (5000, 0)], [0.0, 200.0], [True, False]),
                              sigma=3.0, threshold=0.1)
    assert confident.covariance[0, 0] == pytest.approx(9.0)
    doubtful = estimate_pose(_cands([(0, 0)], [0.1]), sigma=3.0, threshold=0.1)
    assert doubtful.covariance[0, 0] == pytest.approx(9.0 * 4)  # (1 + q/tau)^2 = 4


def test_heading_gives_the_yaw_and_its_variance():
    est = estimate_pose(_cands([(10, 20)], [0.0]), sigma=1.0, threshold=0.1,
                        heading=math.pi / 2, yaw_sigma=0.2)
    # the tracked frame's pose as it is (rig geometry: test_rig.py)
    assert est.position == (10.0, 20.0, 0.0) and est.yaw == pytest.approx(math.pi / 2)
    assert est.quaternion == pytest.approx((0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)))
    assert est.covariance[5, 5] == pytest.approx(0.04)
    with pytest.raises(FmapVprError, match='position'):
        estimate_pose([PlaceMatch(0, 1.0, 0.0, True, None)], sigma=1.0, threshold=0.1)


def test_track_headings_follow_the_route():
    east = np.column_stack([np.arange(10.0), np.zeros(10)])
    assert track_headings(east) == pytest.approx(np.zeros(10))
    square = np.array([(0, 0), (10, 0), (20, 0), (20, 10), (20, 20)], dtype=float)
    h = track_headings(square, baseline_m=2.0)
    # at (10, 0) the neighbours 1 m of travel away are still on the eastward leg
    assert h[1] == pytest.approx(0.0) and h[3] == pytest.approx(math.pi / 2)
    # at the corner the window spans from (10,0) to (20,10): north-east
    assert h[2] == pytest.approx(math.atan2(10, 10))
    assert np.isnan(track_headings(np.zeros((4, 2)))).all()  # a robot that never moved
    assert np.isnan(track_headings(np.zeros((1, 3)))).all()
