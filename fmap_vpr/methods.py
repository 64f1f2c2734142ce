"""The calibration methods, one entry each: paper, self-tuning (auto), Filter Early, Match Late.

Every caller (``fmap-vpr evaluate`` / ``calibrate``, ``make results``, the calibration node,
the benchmarks) hands the calibration pairs and the method's settings to :func:`calibrate`
and gets the mask with a line saying what was done; none puts a method together itself.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from fmap_vpr.acceptance import ground_truth_reach
from fmap_vpr.autotune import AutoTuneResult, choose_calibration
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.feml import calibrate_early
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import attach_acceptance, calibrate_against_database
from fmap_vpr.rerank import RerankSettings

#: Calibration methods: the paper's, self-tuning, Filter Early, Match Late.
METHODS = ('paper', 'auto', 'feml')


@dataclass
class CalibrationPairs:
    """The calibration pairs: query descriptors per layer and their true references.

    ``queries`` maps a layer to the pairs' pooled descriptors (T, C, 5); ``true_indices``
    (T,) are the true DB rows; ``truth`` (T, N), for method auto, the rows that count as
    correct for each pair (None: only the true one); ``stamps`` the query stamps (s);
    ``local`` (T, H, W, C) the pairs' local descriptors (acceptance on re-ranked scores).
    """

    queries: Mapping[str, np.ndarray]
    true_indices: np.ndarray
    truth: np.ndarray | None = None
    stamps: Sequence[float] | None = None
    local: np.ndarray | None = None

    def __post_init__(self) -> None:
        """Check that every layer holds one descriptor per true reference."""
        self.true_indices = np.asarray(self.true_indices, dtype=np.int64)
        for layer, q in self.queries.items():
            if len(q) != self.true_indices.size:
                raise FmapVprError(f'layer {layer}: {len(q)} calibration descriptors for '
                                   f'{self.true_indices.size} true references')
        if self.local is not None and len(self.local) != self.true_indices.size:
            raise FmapVprError(f'{len(self.local)} local descriptors for '
                               f'{self.true_indices.size} pairs')
        if self.stamps is not None and len(self.stamps) != self.true_indices.size:
            raise FmapVprError(f'{len(self.stamps)} stamps for {self.true_indices.size} pairs')

    def __len__(self) -> int:
        """Return the number of pairs T."""
        return int(self.true_indices.size)

    def truth_for(self, num_references: int) -> np.ndarray:
        """Return (T, N): ``truth``, or only each pair's true reference when none is given."""
        if self.truth is not None:
            return np.asarray(self.truth, dtype=bool)
        truth = np.zeros((len(self), num_references), dtype=bool)
        truth[np.arange(len(self)), self.true_indices] = True
        return truth


@dataclass
class MethodSettings:
    """A method's settings and the negative draw (see the calibration functions).

    ``layers``: the candidate layers of ``auto`` (empty: every layer of the pairs), the
    ``[filter, extraction]`` layers of ``feml``; unused by ``paper`` (the DB's layer).
    ``window`` is the quality window auto scores its candidates with (and the acceptance
    thresholds' qualities). ``target_precision``: :func:`calibrate` also chooses the
    acceptance thresholds for it (:mod:`fmap_vpr.acceptance`; None: none). ``stop_rule``,
    ``vote_rule``, ``vote_fraction`` and ``num_negatives`` are the paper's (auto chooses the
    stop rule; feml has its own vote and negatives). ``rerank``: the acceptance thresholds
    are chosen on the re-ranked qualities a recogniser with these settings computes (the
    pairs then carry their local descriptors).
    """

    method: str = 'paper'
    delta: float = 0.1
    delta_mode: str = 'absolute'
    stop_rule: str = 'reference'
    vote_rule: str = 'max_remaining'
    vote_fraction: float = 0.66
    seed: int = 0
    exclusion: int | None = None
    exclusion_m: float | None = None
    num_negatives: int = 1
    negative_candidates: np.ndarray | None = None
    window: int = 20
    layers: Sequence[str] = field(default_factory=tuple)
    target_precision: float | None = None
    rerank: RerankSettings | None = None

    def __post_init__(self) -> None:
        """Refuse an unknown method."""
        if self.method not in METHODS:
            raise FmapVprError(f'method must be one of {", ".join(METHODS)}, got '
                               f'{self.method!r}')


@dataclass
class MethodResult:
    """A method's mask, what it did in words, and (auto) every candidate's figures."""

    mask: FeatureMask
    why: str = ''
    auto: AutoTuneResult | None = None


def calibrate_paper(pairs: CalibrationPairs, db: ReferenceDatabase,
                    settings: MethodSettings) -> MethodResult:
    """Calibrate as the paper: at ``db``'s layer, with the given stop rule and cut-off."""
    mask = calibrate_against_database(
        pairs.queries[db.layer], pairs.true_indices, db, delta=settings.delta,
        delta_mode=settings.delta_mode, stop_rule=settings.stop_rule,
        vote_rule=settings.vote_rule, vote_fraction=settings.vote_fraction,
        num_negatives=settings.num_negatives, pair_stamps=pairs.stamps, seed=settings.seed,
        exclusion=settings.exclusion, exclusion_m=settings.exclusion_m,
        negative_candidates=settings.negative_candidates)
    return MethodResult(mask)


def calibrate_auto(pairs: CalibrationPairs, db: ReferenceDatabase,
                   settings: MethodSettings) -> MethodResult:
    """Calibrate self-tuning: layer and rule chosen by cross-validation over the pairs.

    ``db`` holds the candidate layers (:func:`fmap_vpr.autotune.choose_calibration`).
    """
    choice = choose_calibration(pairs.queries, db, pairs.true_indices,
                                pairs.truth_for(len(db)), settings.window,
                                layers=list(settings.layers) or None,
                                num_negatives=settings.num_negatives,
                                pair_stamps=pairs.stamps, seed=settings.seed,
                                exclusion=settings.exclusion,
                                exclusion_m=settings.exclusion_m,
                                negative_candidates=settings.negative_candidates)
    choice.mask.database_fingerprint = db.fingerprint
    return MethodResult(choice.mask, f'self-tuning chose {choice.why}', choice)


def calibrate_feml(pairs: CalibrationPairs, db: ReferenceDatabase,
                   settings: MethodSettings) -> MethodResult:
    """Calibrate Filter Early, Match Late: ``layers[0]`` of ``db``, matching at ``layers[1]``."""
    if len(settings.layers) != 2:
        raise FmapVprError('Filter Early, Match Late needs [filter, extraction] layers, got '
                           f'{list(settings.layers)}')
    filter_layer, extraction_layer = settings.layers
    mask = calibrate_early(pairs.queries[filter_layer], pairs.true_indices,
                           db.for_layer(filter_layer), extraction_layer, delta=settings.delta,
                           delta_mode=settings.delta_mode, stop_rule=settings.stop_rule,
                           pair_stamps=pairs.stamps, seed=settings.seed,
                           exclusion=settings.exclusion, exclusion_m=settings.exclusion_m,
                           negative_candidates=settings.negative_candidates)
    return MethodResult(mask, f'Filter Early, Match Late: matching at {extraction_layer}')


CALIBRATORS: dict[str, Callable[[CalibrationPairs, ReferenceDatabase, MethodSettings],
                                MethodResult]] = {
    'paper': calibrate_paper, 'auto': calibrate_auto, 'feml': calibrate_feml}


def calibrate(pairs: CalibrationPairs, db: ReferenceDatabase,
              settings: MethodSettings) -> MethodResult:
    """Calibrate with ``settings.method`` (one of :data:`METHODS`).

    With ``settings.target_precision`` the acceptance thresholds are chosen too (recorded
    in the mask, see :func:`add_acceptance`).
    """
    return add_acceptance(CALIBRATORS[settings.method](pairs, db, settings), pairs, db,
                          settings)


def add_acceptance(result: MethodResult, pairs: CalibrationPairs, db: ReferenceDatabase,
                   settings: MethodSettings) -> MethodResult:
    """Choose ``result``'s acceptance thresholds for ``settings.target_precision``.

    A match counts as right within the reach of the pairs' truth
    (:func:`fmap_vpr.acceptance.ground_truth_reach`). Not for Filter Early, Match Late
    masks (the pairs are described at the filter layer, not the matched one).
    """
    mask = result.mask
    if not settings.target_precision or mask.extraction_layer:
        return result
    acceptance = attach_acceptance(
        mask, db, pairs.queries[mask.layer], pairs.true_indices, window=settings.window,
        tolerance=ground_truth_reach(pairs.truth_for(len(db)), pairs.true_indices),
        exclusion=settings.exclusion, target_precision=settings.target_precision,
        rerank=settings.rerank, query_local=pairs.local)
    why = f'{result.why}; ' if result.why else ''
    return replace(result, why=why + acceptance.summary())
