"""When distinct places look alike: the rivals of the best candidate and their spread.

The candidates of a frame are distinct places (:func:`fmap_vpr.matching.distinct_top`),
best first. A candidate ``i`` after the best has the quality ratio ``q_i = log O_i / log
O_best`` (:func:`fmap_vpr.matching.quality_at`: the best lies outside its window), so its
min-max normalised score is ``O_i = O_best ** q_i`` with ``O_best = 1 - FLOOR``: 0.999 for a
tie with the best, the floor 0.001 for a reference no better than the worst.

The accept decision bounds how close the nearest distinct place may come: the best is
accepted when ``q_best = log O_best / log O_2 <= threshold``, i.e. when the best place
outside its window has ``q_2 >= 1 / threshold``. A candidate **rivals** the best when it
comes within ``factor`` times that bound: ``q_i * threshold <= factor``. With ``factor``
1 an accepted frame has no rival (the acceptance already excluded it); with ``factor`` > 1
a rival is a place the decision rule judged far enough, but not by much. The rule is scale
free as the quality is: the same ``factor`` serves every calibrated threshold.

A frame with rivals is **ambiguous**. Its pose covariance covers them: the similarity-
weighted second moment of the best's and the rivals' positions around the best,
``sum_i w_i (p_i - p_best)(p_i - p_best)^T / sum_i w_i`` with ``w_i = O_i``
(:func:`rival_spread`). With one rival as similar as the best it lies at sqrt(2) sigma of
the spread; with K - 1 rivals each lies within sqrt(K / O_min) sigma.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import FLOOR, PlaceMatch

#: A distinct candidate rivals the best when its quality x the threshold <= this (see the
#: module docstring; chosen on the tuning protocols of docs/results.md).
DEFAULT_RIVAL_FACTOR = 2.0
#: The best candidate's normalised score.
BEST_SCORE = 1.0 - FLOOR


def normalised_score(quality: float) -> float:
    """Return the min-max normalised score ``O`` of a candidate after the best."""
    return BEST_SCORE ** max(0.0, float(quality)) if math.isfinite(quality) else 0.0


def rivals(candidates: Sequence[PlaceMatch], threshold: float,
           factor: float = DEFAULT_RIVAL_FACTOR) -> list[PlaceMatch]:
    """Return the candidates after the best that rival it (``quality * threshold <= factor``).

    ``threshold``: the accept decision's (0: nothing is accepted, no rival).
    """
    if not (threshold >= 0 and factor >= 0):
        raise FmapVprError('threshold and factor must be >= 0')
    if threshold == 0:
        return []
    return [c for c in candidates[1:] if c.quality * threshold <= factor]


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


def assess(candidates: Sequence[PlaceMatch], threshold: float,
           factor: float = DEFAULT_RIVAL_FACTOR) -> Ambiguity:
    """Return the :class:`Ambiguity` of a frame's candidates (best first)."""
    if not candidates:
        raise FmapVprError('no candidates')
    found = rivals(candidates, threshold, factor)
    best = candidates[0]
    with_positions = [c for c in found if c.position is not None]
    if best.position is None or not with_positions:
        return Ambiguity(tuple(c.reference_index for c in found), np.zeros((3, 3)), 0.0)
    spread = rival_spread(best, with_positions)
    d = np.asarray([c.position for c in with_positions]) - np.asarray(best.position)
    return Ambiguity(tuple(c.reference_index for c in found), spread,
                     float(np.linalg.norm(d, axis=1).max()))


def rival_spread(best: PlaceMatch, found: Sequence[PlaceMatch]) -> np.ndarray:
    """Return ``sum_i w_i d_i d_i^T / sum_i w_i`` over the best (d = 0) and its rivals.

    ``d_i`` = rival position - best position, ``w_i`` its normalised score (the best's
    weight is :data:`BEST_SCORE`). Every one needs a position.
    """
    p0 = np.asarray(best.position, dtype=np.float64)
    d = np.asarray([c.position for c in found], dtype=np.float64).reshape(-1, 3) - p0
    w = np.array([normalised_score(c.quality) for c in found])
    return (d * w[:, None]).T @ d / (BEST_SCORE + w.sum())
