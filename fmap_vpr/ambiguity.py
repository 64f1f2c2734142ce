"""When distinct places look alike: the rivals of the best candidate and their spread.

The candidates of a frame are distinct places (:func:`fmap_vpr.matching.distinct_top`),
best first. A candidate ``i`` after the best has the quality ratio ``q_i = log O_i / log
O_best`` (:func:`fmap_vpr.matching.quality_at`: the best lies outside its window), so its
min-max normalised score is ``O_i = O_best ** q_i`` with ``O_best = 1 - FLOOR``: 0.999 for a
tie with the best, the floor 0.001 for a place no better than the worst reference. The
same holds for sequence candidates (their scores are normalised the same way), so the rule
is scale free: one ``min_score`` serves single frames and sequences, every dataset.

A candidate **rivals** the best when ``O_i >= min_score``; a frame with rivals is
**ambiguous**. An accepted frame can have rivals only when its acceptance threshold
``t`` lets the nearest distinct place come above ``min_score`` (``O_2 <= O_best ** (1 /
t)``): with the calibrated sequence thresholds (about 0.005 .. 0.015: ``O_2 <= 0.83 ..
0.94``) rarely; with a loose fixed threshold (0.1: ``O_2 <= 0.99``) often, and those are
the accepts that are wrong most often.

The pose covariance of an ambiguous frame covers the rivals: the similarity-weighted
second moment of the best's and the rivals' positions around the best, ``sum_i w_i (p_i
- p_best)(p_i - p_best)^T / sum_i w_i`` with ``w_i = O_i`` (:func:`rival_spread`). With
one rival as similar as the best it lies at sqrt(2) sigma of the spread; of K places, a
rival of weight ``w`` lies within sqrt(K / w) sigma.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import FLOOR, PlaceMatch

#: A distinct candidate whose normalised score is at least this rivals the best (chosen on
#: the tuning protocols of docs/results.md: see docs/ros_nodes.md, place_pose).
DEFAULT_RIVAL_SCORE = 0.9
#: The best candidate's normalised score.
BEST_SCORE = 1.0 - FLOOR


def normalised_score(quality: float) -> float:
    """Return the min-max normalised score ``O`` of a candidate after the best."""
    return BEST_SCORE ** max(0.0, float(quality)) if math.isfinite(quality) else 0.0


def rivals(candidates: Sequence[PlaceMatch], min_score: float = DEFAULT_RIVAL_SCORE
           ) -> list[PlaceMatch]:
    """Return the candidates after the best whose normalised score is >= ``min_score``.

    ``min_score`` in (0, 1]; above 0.999 nothing rivals.
    """
    if not 0 < min_score <= 1:
        raise FmapVprError(f'the rival score must be in (0, 1], got {min_score}')
    return [c for c in candidates[1:] if normalised_score(c.quality) >= min_score]


@dataclass(frozen=True)
class Ambiguity:
    """The rivals of a frame's best candidate (see the module docstring).

    ``rivals``: their reference rows, best first; ``spread``: the 3x3 weighted second
    moment of the positions around the best's (zeros without positions); ``distance_m``:
    the farthest rival's distance from the best (0 without rivals or positions).
    """

    rivals: tuple[int, ...]
    spread: np.ndarray
    distance_m: float

    @property
    def ambiguous(self) -> bool:
        """Return True when some distinct place rivals the best."""
        return bool(self.rivals)


def assess(candidates: Sequence[PlaceMatch], min_score: float = DEFAULT_RIVAL_SCORE
           ) -> Ambiguity:
    """Return the :class:`Ambiguity` of a frame's candidates (best first)."""
    if not candidates:
        raise FmapVprError('no candidates')
    found = rivals(candidates, min_score)
    best = candidates[0]
    with_positions = [c for c in found if c.position is not None]
    if best.position is None or not with_positions:
        return Ambiguity(tuple(c.reference_index for c in found), np.zeros((3, 3)), 0.0)
    d = np.asarray([c.position for c in with_positions]) - np.asarray(best.position)
    return Ambiguity(tuple(c.reference_index for c in found),
                     rival_spread(best, with_positions),
                     float(np.linalg.norm(d, axis=1).max()))


def rival_spread(best: PlaceMatch, found: Sequence[PlaceMatch]) -> np.ndarray:
    """Return ``sum_i w_i d_i d_i^T / sum_i w_i`` over the best (d = 0) and its rivals.

    ``d_i`` = rival position - best position, ``w_i`` its normalised score (the best's
    weight is :data:`BEST_SCORE`). Every one needs a position.
    """
    p0 = np.asarray(best.position, dtype=np.float64)
    d = np.asarray([c.position for c in found], dtype=np.float64).reshape(-1, 3) - p0
    w = np.array([normalised_score(c.quality) for c in found])
    spread: np.ndarray = (d * w[:, None]).T @ d / (BEST_SCORE + w.sum())
    return spread
