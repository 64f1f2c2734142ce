"""The decision a navigation stack acts on: which rule accepts a frame's best place.

Two rules, one threshold each (from the calibration, :mod:`fmap_vpr.acceptance`, unless
the user fixes one):

- ``sequence`` (default): the frame joins the sequence matcher
  (:class:`~fmap_vpr.sequence.SequenceMatcher`); once the sequence is full, its best place
  is accepted when its sequence quality <= the sequence threshold and its best continues
  the previous frame's. While the sequence warms up (the first ``length - 1`` frames after
  start-up, a reset, a stamp gap or the clock going backwards) the partial sequence decides
  the same way once it holds :data:`~fmap_vpr.pipeline.WARM_UP_SEQUENCE_FRAMES` frames;
  the frames before fall back to single-frame matching with the single-frame threshold
  (relocalisation right after a reset; under strong appearance change that threshold
  accepts almost nothing, by design).

  **Relocalisation check** (:class:`PlaceTrack`): a place the rule would accept that lies
  off the track of the accepted decisions (more than
  :data:`~fmap_vpr.acceptance.TRACK_SLACK` references behind the newest accepted place, or
  further ahead than ``v_max`` references per frame period since it, + the slack) claims
  the robot is elsewhere: such a claim is accepted once it has held
  :data:`RELOCALIZE_FRAMES` consecutive frames, or at once when the frame on its own passes
  the single-frame threshold within ``window`` of it. A sequence that drifts onto a wrong
  stretch is thus rejected until that stretch has held for 5 frames. The track starts empty
  (start-up, a new mask, a stamp going backwards: a new stream), and the first accepted
  place needs no confirmation; a stamp gap keeps it (the robot moved on: the track's reach
  grows with the time since). A robot that stops stays on its track (behind by at most the
  slack); its frames leave the velocity range of the lines, the sequence quality degrades
  and they are rejected until it drives on. Driving the route backwards no
  positive-velocity line fits the true place: frames are mostly rejected, and a spurious
  forward line that passes the threshold lies behind the track, so it must hold 5 frames;
  after a long loss the track's reach ahead is wide and checks little.

  **On-track threshold**: a full sequence whose best lies on the track (the same span,
  ``k`` frame periods after the newest accept, ``k`` up to the sequence length) is
  accepted at the looser calibrated threshold for ``k``
  (:func:`~fmap_vpr.acceptance.choose_on_track`: such a best is wrong only when a wrong
  match lands in that narrow region, so the precision is estimated with that chance),
  still subject to the continuity check; every other frame (warm-up, no track yet, off
  the track, ``k`` beyond the sequence length) keeps the sequence threshold and the
  check. It rests on the track: a wrong accepted place lends it to the frames whose best
  stays there (they continue the wrong line), while the frames at the true place are
  claims as above. A fixed ``threshold`` has no on-track threshold.
- ``single``: every frame on its own, accepted when its quality <= the single threshold.

:func:`run_decisions` feeds a whole query stream through the same
:meth:`fmap_vpr.pipeline.PlaceRecognizer.recognise_frame` that the recognition node calls,
so offline reports and the node's decisions are the same numbers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.acceptance import RULE_SEQUENCE, RULE_SINGLE, Acceptance, track_span
from fmap_vpr.errors import FmapVprError

if TYPE_CHECKING:  # the pipeline imports this module
    from fmap_vpr.pipeline import PlaceRecognizer

RULES = (RULE_SEQUENCE, RULE_SINGLE)
#: An accepted place off the track of the accepted decisions (a relocalisation claim) is
#: accepted once it has held for this many consecutive frames (each passing the sequence
#: threshold and continuing the one before), or at once when the frame on its own passes
#: the single-frame threshold there. Chosen on the tuning protocols of docs/results.md.
RELOCALIZE_FRAMES = 5
#: Where a rule's threshold came from.
SOURCE_CALIBRATED = 'calibrated'
SOURCE_FIXED = 'fixed'
SOURCE_NONE = 'none'
#: Which threshold decided a frame (:attr:`fmap_vpr.pipeline.Recognition.decided_by`).
BY_SINGLE, BY_SEQUENCE, BY_ON_TRACK = 'single', 'sequence', 'on_track'


@dataclass(frozen=True)
class DecisionSettings:
    """Rule and thresholds of the accept decision.

    ``source``: ``calibrated`` (the mask's acceptance record), ``fixed`` (the user's
    ``threshold`` for both rules) or ``none`` (no calibrated threshold yet: nothing is
    accepted). ``on_track``: the calibrated sequence thresholds for a full sequence whose
    best lies on the track of the accepted decisions, per frame period since the newest
    accept (:class:`~fmap_vpr.acceptance.OnTrackChoice`; empty: none, the sequence
    threshold everywhere, as with a fixed threshold).
    """

    rule: str
    single_threshold: float
    sequence_threshold: float
    source: str
    on_track: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        """Refuse an unknown rule or a negative threshold."""
        if self.rule not in RULES:
            raise FmapVprError(f'decision rule must be one of {", ".join(RULES)}, '
                               f'got {self.rule!r}')
        if not (self.single_threshold >= 0 and self.sequence_threshold >= 0
                and all(t >= 0 for t in self.on_track)):
            raise FmapVprError('thresholds must be >= 0')

    @property
    def threshold(self) -> float:
        """Return the threshold of the rule's main decision."""
        return self.sequence_threshold if self.rule == RULE_SEQUENCE else self.single_threshold

    def on_track_threshold(self, frames: float) -> float:
        """Return the sequence threshold on the track ``frames`` periods after an accept.

        The calibrated on-track threshold for that many periods (rounded, at least 1);
        beyond the calibrated ones, or without any, the sequence threshold.
        """
        k = max(1, round(frames))
        return self.on_track[k - 1] if k <= len(self.on_track) else self.sequence_threshold

    @classmethod
    def resolve(cls, rule: str, acceptance: Acceptance | None,
                fixed: float | None = None) -> DecisionSettings:
        """Return the settings: ``fixed`` if given, else the calibrated ones, else none.

        A calibrated record without a sequence choice serves the sequence rule with its
        single-frame threshold for both (the qualities share the scale-free ratio).
        """
        if fixed is not None:
            return cls(rule, float(fixed), float(fixed), SOURCE_FIXED)
        if acceptance is None:
            return cls(rule, 0.0, 0.0, SOURCE_NONE)
        single = acceptance.single.threshold
        sequence = acceptance.sequence.threshold if acceptance.sequence else single
        on_track = (() if acceptance.on_track is None or rule != RULE_SEQUENCE
                    else acceptance.on_track.thresholds)
        return cls(rule, single, sequence, SOURCE_CALIBRATED, tuple(on_track))

    def as_dict(self) -> dict[str, Any]:
        """Return the settings for reports."""
        return {'rule': self.rule, 'threshold': self.threshold,
                'single_threshold': self.single_threshold,
                'sequence_threshold': self.sequence_threshold, 'source': self.source,
                'on_track_thresholds': list(self.on_track)}


@dataclass
class PlaceTrack:
    """Where the accepted decisions have put the robot, and a claim to move it elsewhere.

    ``place``: reference index and stamp of the newest accepted decision (None: none since
    start-up or since the stream restarted); ``previous``: the previous frame's best and
    stamp (the continuity check); ``claim``: consecutive frames the current off-track
    claim has held.
    """

    place: tuple[int, float] | None = None
    previous: tuple[int, float] | None = None
    claim: int = 0

    def admits(self, best: int, stamp: float, period: float | None, v_max: float) -> bool:
        """Return True when ``best`` at ``stamp`` lies on the track of the accepted place.

        On the track: within :func:`~fmap_vpr.acceptance.track_span` of the newest
        accepted place: at most :data:`~fmap_vpr.acceptance.TRACK_SLACK` references behind
        it and at most ``v_max`` references per frame period ahead of it (+ the slack),
        over the time since. Without an accepted place (start-up, a new stream) every place
        is: nothing contradicts it.
        """
        if self.place is None:
            return True
        behind, ahead = track_span(v_max, self.frames_since(stamp, period))
        return behind <= best - self.place[0] <= ahead

    def frames_since(self, stamp: float, period: float | None) -> float:
        """Return the frame periods (>= 1) from the newest accepted place to ``stamp``."""
        if self.place is None or not period:
            return 1.0
        return max(1.0, (stamp - self.place[1]) / period)

    def decide(self, accepted: bool, best: int, stamp: float, on_track: bool,
               confirmed: Callable[[], bool]) -> bool:
        """Return the decision of a frame the rule would accept (``accepted``) and update.

        A frame off the track (``on_track`` False) is a relocalisation claim: accepted
        when it has held :data:`RELOCALIZE_FRAMES` frames or ``confirmed()`` (called only
        then) says the single frame agrees.
        """
        if accepted and not on_track:
            self.claim += 1
            accepted = self.claim >= RELOCALIZE_FRAMES or confirmed()
        elif not accepted:
            self.claim = 0
        if accepted:
            self.accept(best, stamp)
        return accepted

    def accept(self, best: int, stamp: float) -> None:
        """Record an accepted decision: the track moves there, any claim is settled."""
        self.place, self.claim = (best, stamp), 0


@dataclass
class DecisionRun:
    """Decisions over a query stream, one entry per frame (see :func:`run_decisions`).

    ``decided_by``: the threshold each frame was held to (``BY_*``; empty when unknown).
    """

    best: np.ndarray
    quality: np.ndarray
    accepted: np.ndarray
    basis: list[str]
    decided_by: list[str] = field(default_factory=list)

    def on_track_fraction(self) -> float:
        """Return the fraction of the frames accepted at the on-track threshold."""
        hits = sum(a and d == BY_ON_TRACK for a, d in zip(self.accepted, self.decided_by,
                                                           strict=True))
        return float(hits) / max(1, self.accepted.size)

    def summary(self, right: ArrayLike) -> dict[str, Any]:
        """Return precision, accepted fraction and false accepts given right flags (M,).

        Precision is None when nothing was accepted (JSON has no NaN).
        """
        right = np.asarray(right, dtype=bool)
        acc = self.accepted
        n_acc = int(acc.sum())
        false = int((acc & ~right).sum())
        return {'precision': (n_acc - false) / n_acc if n_acc else None,
                'accepted_fraction': n_acc / max(1, acc.size), 'false_accepts': false,
                'false_accepts_per_1000': 1000.0 * false / max(1, acc.size),
                'frames': int(acc.size)}


def run_decisions(recognizer: PlaceRecognizer, pooled: ArrayLike, stamps: ArrayLike,
                  local: ArrayLike | None = None) -> DecisionRun:
    """Feed queries (M, C, 5) taken at ``stamps`` (M,) through ``recognizer`` in order.

    ``recognizer`` is a :class:`~fmap_vpr.pipeline.PlaceRecognizer` with ``decision``
    settings; its sequence state is reset first, so the run starts as a fresh node.
    ``local`` (M, H, W, C): the frames' local descriptors, for a recogniser that re-ranks.
    """
    pooled = np.asarray(pooled)
    stamps = np.asarray(stamps, dtype=np.float64)
    if pooled.shape[0] != stamps.shape[0]:
        raise FmapVprError(f'{stamps.shape[0]} stamps for {pooled.shape[0]} frames')
    recognizer.restart()
    local = None if local is None else np.asarray(local)
    m = pooled.shape[0]
    best, quality = np.empty(m, dtype=np.int64), np.empty(m)
    accepted = np.zeros(m, dtype=bool)
    basis, decided_by = [], []
    for i in range(m):
        result = recognizer.recognise_frame(pooled[i], float(stamps[i]),
                                            local=None if local is None else local[i])
        top = result.candidates[0]
        best[i], quality[i], accepted[i] = top.reference_index, top.quality, top.accepted
        basis.append(result.basis)
        decided_by.append(result.decided_by)
    return DecisionRun(best, quality, accepted, basis, decided_by)
