"""The sequence rule's relocalisation check (fmap_vpr.decisions.PlaceTrack), worked by hand.

A synthetic route: query frame k shows reference ``route[k]`` exactly (plus a little noise),
so the sequence locks on where the frames are; what the check adds is read off the route.
"""

import math

import numpy as np

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import RELOCALIZE_FRAMES, DecisionSettings, PlaceTrack, run_decisions
from fmap_vpr.pipeline import PlaceRecognizer
from fmap_vpr.sequence import SequenceParams

N = 160


def test_the_track_admits_a_stop_and_the_velocity_range_ahead():
    track = PlaceTrack()
    assert track.admits(123, 0.0, 1.0, 1.2)  # nothing accepted yet: nothing contradicts
    track.accept(100, 10.0)
    # one frame later: 2 behind (a stop, dense references) .. ceil(1.2) + 2 = 4 ahead
    assert [track.admits(b, 11.0, 1.0, 1.2) for b in (97, 98, 104, 105)] == \
        [False, True, True, False]
    # ten frames later (at 0.5 s a frame: 5 s): up to ceil(12) + 2 = 14 ahead
    assert track.admits(114, 15.0, 0.5, 1.2) and not track.admits(115, 15.0, 0.5, 1.2)
    # a claim holds RELOCALIZE_FRAMES frames, unless the single frame confirms it at once
    decisions = [track.decide(True, 150 + k, 16.0 + k, False, lambda: False)
                 for k in range(RELOCALIZE_FRAMES)]
    assert decisions == [False] * (RELOCALIZE_FRAMES - 1) + [True]
    assert track.place == (150 + RELOCALIZE_FRAMES - 1, 16.0 + RELOCALIZE_FRAMES - 1)
    assert track.decide(True, 20, 30.0, False, lambda: True) and track.place == (20, 30.0)
    # a rejected frame ends a claim: it starts again
    track.decide(True, 90, 31.0, False, lambda: False)
    track.decide(False, 91, 32.0, False, lambda: False)
    assert track.claim == 0


def _route_db(seed=0):
    rng = np.random.default_rng(seed)
    refs = rng.random((N, 24, 5)).astype(np.float32)
    return ReferenceDatabase(refs, {'backbone': 'b', 'layer': 'l', 'num_maps': 24}), rng


def _run(route, single_threshold=0.0, stamps=None):
    db, rng = _route_db()
    queries = db.descriptors[np.asarray(route)] + rng.normal(
        0, 0.01, (len(route), 24, 5)).astype(np.float32)
    settings = DecisionSettings('sequence', single_threshold, 0.01, 'fixed')
    recognizer = PlaceRecognizer(db, 5, top_k=1, decision=settings,
                                 sequence=SequenceParams(length=5, frame_period=1.0))
    stamps = np.arange(len(route), dtype=float) if stamps is None else np.asarray(stamps)
    return run_decisions(recognizer, queries, stamps)


def test_a_jump_to_another_stretch_holds_five_frames_before_it_is_accepted():
    # the robot drives references 10..39, then is carried to 100 and drives on (a kidnap:
    # the same shape as a sequence that locks onto a wrong stretch)
    route = list(range(10, 40)) + list(range(100, 130))
    run = _run(route)
    assert (run.best[5:30] == np.arange(15, 40)).all() and run.accepted[5:30].all()
    # (the first frames after the jump still extend the old line: the sequence's lag)
    after = np.flatnonzero(run.accepted[30:] & (run.best[30:] >= 100))
    locked = np.flatnonzero(run.best[30:] == np.arange(100, 130))
    # the sequence has locked on (its best continues) from some frame on; without the check
    # that frame's successor would be accepted at once; with it the claim must hold 5 frames
    first_lock = next(k for k in locked if k + 1 in locked)
    assert after[0] == first_lock + 1 + RELOCALIZE_FRAMES - 1
    assert run.accepted[30 + after[0]:].all()
    assert (run.best[30 + after] == np.arange(100, 130)[after]).all()
    # when the frame alone accepts the same place, the claim is confirmed at once
    fast = _run(route, single_threshold=1.0)
    assert np.flatnonzero(fast.accepted[30:] & (fast.best[30:] >= 100))[0] == first_lock + 1


def test_stops_and_new_streams_need_no_confirmation():
    # a stop of 8 frames at reference 30, then driving on: the places after the stop are on
    # the track (at most 2 behind the last accepted one .. ahead at the velocity range)
    route = list(range(10, 31)) + [30] * 8 + list(range(31, 60))
    run = _run(route)
    resumed = 21 + 8
    accepted = np.flatnonzero(run.accepted[resumed:])
    assert accepted.size > 20
    assert (run.best[resumed + accepted] == np.arange(31, 60)[accepted]).all()
    # the first accepted frame after the stop is the first the continuity check allows: a
    # frame whose sequence best continues the previous one, with no 5-frame hold
    continuing = [k for k in range(1, 29) if run.best[resumed + k] - run.best[resumed + k - 1]
                  in range(-2, 5) and run.quality[resumed + k] <= 0.01]
    assert accepted[0] == continuing[0]
    # a stamp going backwards (a replayed bag) starts a new stream: the old track is gone,
    # so a place far from it is accepted as soon as the sequence accepts it
    route2 = list(range(10, 40)) + list(range(100, 130))
    stamps = np.r_[np.arange(30.0), np.arange(30.0)]
    replay = _run(route2, stamps=stamps)
    kidnap = _run(route2)
    first_replay = np.flatnonzero(replay.accepted[30:])[0]
    assert first_replay < np.flatnonzero(kidnap.accepted[30:] & (kidnap.best[30:] >= 100))[0]
    assert replay.best[30 + first_replay] == 100 + first_replay
    assert math.isfinite(replay.quality[30 + first_replay])



def _run_on_track(route, strict, on_track=()):
    """The route of :func:`_run` at sequence threshold ``strict``, with on-track thresholds."""
    db, rng = _route_db()
    queries = db.descriptors[np.asarray(route)] + rng.normal(
        0, 0.01, (len(route), 24, 5)).astype(np.float32)
    settings = DecisionSettings('sequence', 0.0, strict, 'fixed', tuple(on_track))
    recognizer = PlaceRecognizer(db, 5, top_k=1, decision=settings,
                                 sequence=SequenceParams(length=5, frame_period=1.0))
    return run_decisions(recognizer, queries, np.arange(len(route), dtype=float))


def test_on_track_threshold_accepts_what_continues_the_accepted_place():
    route = list(range(10, 70))
    loose = _run_on_track(route, 1.0)  # every full sequence passes: the qualities
    full = np.asarray(loose.basis) == 'sequence'
    strict = float(np.median(loose.quality[full]))  # about half pass on their own
    plain = _run_on_track(route, strict)
    track = _run_on_track(route, strict, [1.0] * 5)
    # without on-track thresholds: exactly the frames at or below the sequence threshold
    # (after the first, which has no previous best to continue)
    first = np.flatnonzero(full)[0]
    assert (plain.accepted[first + 1:] == (plain.quality[first + 1:] <= strict)).all()
    # with them: once a place is accepted, every frame whose best continues it on the
    # route is accepted, the ones above the sequence threshold by the on-track threshold
    start = np.flatnonzero(track.accepted)[0]
    assert track.accepted[start:].all() and (track.best[start:] == route[start:]).all()
    by = np.asarray(track.decided_by)
    above = np.flatnonzero(track.quality[start + 1:] > strict) + start + 1
    assert above.size > 5 and (by[above] == 'on_track').all()
    assert not plain.accepted[above].any()
    # a fixed threshold resolves with no on-track thresholds: the plain rule
    assert DecisionSettings.resolve('sequence', None, 0.2).on_track == ()
    assert track.decided_by[:2] == ['single', 'single']  # warm-up: single frames


def test_on_track_threshold_does_not_serve_a_wrong_track():
    # kidnapped from reference 39 to 100: the track of the accepted places is now wrong,
    # and the frames at the true place lie off it. Their qualities above the sequence
    # threshold must not be accepted by the on-track threshold, however loose: the claim
    # still holds RELOCALIZE_FRAMES frames at the sequence threshold.
    route = list(range(10, 40)) + list(range(100, 130))
    loose = _run_on_track(route, 1.0)
    strict = float(np.quantile(loose.quality[np.asarray(loose.basis) == 'sequence'], 0.8))
    plain = _run_on_track(route, strict)
    track = _run_on_track(route, strict, [1.0] * 5)
    far = track.best >= 100
    first = np.flatnonzero(track.accepted & far)[0]
    assert first == np.flatnonzero(plain.accepted & (plain.best >= 100))[0]
    # no frame at the true place used the on-track threshold before the claim was accepted
    by = np.asarray(track.decided_by)
    assert (by[np.flatnonzero(far[:first])] == 'sequence').all()
    # the claim's frames: RELOCALIZE_FRAMES consecutive ones passing the sequence threshold
    # and continuing each other end at the first accept
    run = [track.quality[k] <= strict and far[k - 1]
           and track.best[k] - track.best[k - 1] in range(-2, 5)
           for k in range(first - RELOCALIZE_FRAMES + 1, first + 1)]
    assert all(run)
    # what the wrong track does get: frames that still continue the old line (the
    # sequence's lag behind the kidnap), accepted on it, never past the sequence length
    wrong = np.flatnonzero(track.accepted[30:] & ~far[30:])
    assert (wrong < 5).all() and (track.best[30 + wrong] < 100).all()
