"""Self-tuning calibration: choose the layer and the cut-off from the calibration pairs only.

The paper's absolute cut-off (0.1) depends on the scale of a layer's activations, and which
layer suits a robot depends on its camera and route. :func:`choose_calibration` tries every
candidate (layer, stop rule, cut-off) by cross-validation over the calibration pairs: the
mask is calibrated on the other folds and the held-out pairs are matched against the whole
reference database with it. The candidate whose held-out pairs are recognised best wins
(recall@1, then mean reciprocal rank of the true reference, then the earlier layer and
the simpler rule); the final mask is calibrated on all pairs with it. No test frame is
ever used, and the mask records the choice and why.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import Matcher
from fmap_vpr.pipeline import MIN_CALIBRATION_PAIRS, calibrate_against_database, exact_matcher
from fmap_vpr.pooling import flatten_descriptors


@dataclass(frozen=True)
class Rule:
    """One way to calibrate: a stop rule and cut-off, or ``none`` (keep every map)."""

    stop_rule: str
    delta_mode: str = 'absolute'
    delta: float = 0.1

    @property
    def label(self) -> str:
        """Return a short name, e.g. ``reference relative 1``."""
        if self.stop_rule == 'none':
            return 'all maps'
        return f'{self.stop_rule} {self.delta_mode} {self.delta:g}'


#: Candidate rules: no filtering, the paper's cut-off, the scale-free rule at three cut-offs
#: and the paper's local-maximum wording.
DEFAULT_RULES = (Rule('none'), Rule('reference', 'absolute', 0.1),
                 Rule('reference', 'relative', 0.5), Rule('reference', 'relative', 1.0),
                 Rule('reference', 'relative', 2.0), Rule('local_max', 'absolute', 0.0))


@dataclass
class Trial:
    """Cross-validated figures of one candidate."""

    layer: str
    rule: Rule
    recall_at_1: float
    mean_reciprocal_rank: float
    maps_kept: float

    def as_dict(self) -> dict[str, Any]:
        """Return a JSON/YAML-serialisable form."""
        return {'layer': self.layer, 'rule': self.rule.label,
                'recall_at_1': round(self.recall_at_1, 4),
                'mean_reciprocal_rank': round(self.mean_reciprocal_rank, 4),
                'maps_kept': round(self.maps_kept, 1)}


@dataclass
class AutoTuneResult:
    """The chosen candidate, every candidate's figures, and the final mask."""

    mask: FeatureMask
    chosen: Trial
    trials: list[Trial]
    why: str


def _fold_of(num_pairs: int, folds: int) -> np.ndarray:
    """Interleaved folds (pair i in fold i % folds): each fold spans the whole section."""
    return np.arange(num_pairs) % folds


def _ranks(matcher: Matcher, queries: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Rank (1 = best) of the most similar true reference of each query (inf: none)."""
    sims = matcher.batch_similarities(queries)[1]
    out = np.full(len(queries), np.inf)
    for i, row in enumerate(sims):
        true = np.flatnonzero(truth[i])
        if true.size:
            out[i] = 1 + int((row > row[true].max()).sum())
    return out


def choose_calibration(queries: Mapping[str, ArrayLike], db: ReferenceDatabase,
                       true_indices: ArrayLike, truth: ArrayLike, window: int, *,
                       layers: Sequence[str] | None = None,
                       rules: Sequence[Rule] = DEFAULT_RULES, folds: int = 5,
                       **calibration: Any) -> AutoTuneResult:
    """Choose layer and rule by cross-validation over the calibration pairs; calibrate.

    ``queries`` maps each candidate layer to the calibration frames' pooled descriptors
    (T, C_l, V); ``db`` holds those layers (:attr:`ReferenceDatabase.layers`);
    ``true_indices`` (T,) are the pairs' true references and ``truth`` (T, N) the
    references that count as correct for each pair (within the ground-truth tolerance).
    ``calibration`` goes to :func:`fmap_vpr.pipeline.calibrate_against_database`
    (seed, exclusion, negatives...).
    """
    layers = list(layers or queries)
    true_indices = np.asarray(true_indices, dtype=np.int64)
    truth = np.asarray(truth, dtype=bool)
    t = true_indices.size
    if truth.shape != (t, len(db)):
        raise FmapVprError(f'truth must be ({t}, {len(db)}), got {truth.shape}')
    folds = int(min(folds, t // MIN_CALIBRATION_PAIRS))
    if folds < 2:
        raise FmapVprError(f'self-tuning needs at least {2 * MIN_CALIBRATION_PAIRS} '
                           f'calibration pairs, got {t}')
    fold = _fold_of(t, folds)
    trials: list[Trial] = []
    for layer in layers:
        view = db.for_layer(layer)
        q = np.asarray(queries[layer], dtype=np.float32)
        if q.shape[1:] != view.descriptors.shape[1:] or len(q) != t:
            raise FmapVprError(f'layer {layer}: calibration descriptors {q.shape} do not fit '
                               f'the database ({t}, {view.num_maps}, {view.values})')
        for rule in rules:
            ranks, kept = np.empty(t), []
            for k in range(folds):
                train, test = fold != k, fold == k
                kept_maps = (np.arange(view.num_maps) if rule.stop_rule == 'none' else
                             _calibrate(q[train], true_indices[train], view, rule,
                                        calibration).kept)
                kept.append(kept_maps.size)
                matcher = exact_matcher(view, kept_maps, window)
                ranks[test] = _ranks(matcher, flatten_descriptors(q[test], kept_maps,
                                                                  view.values),
                                     truth[test])
            trials.append(Trial(layer, rule, float(np.mean(ranks == 1)),
                                float(np.mean(1.0 / ranks)), float(np.mean(kept))))
    order = {layer: i for i, layer in enumerate(db.for_layer(layers[0]).layers)}
    # Ties: the earlier layer (cheaper), then the earlier rule (no filtering first).
    best = max(trials, key=lambda tr: (tr.recall_at_1, tr.mean_reciprocal_rank,
                                       -order.get(tr.layer, 0)))
    view = db.for_layer(best.layer)
    q = np.asarray(queries[best.layer], dtype=np.float32)
    if best.rule.stop_rule == 'none':
        mask = FeatureMask.all_maps(view.backbone, view.layer, view.num_maps)
    else:
        mask = _calibrate(q, true_indices, view, best.rule, calibration)
    runner_up = max((tr for tr in trials if tr is not best),
                    key=lambda tr: (tr.recall_at_1, tr.mean_reciprocal_rank), default=None)
    why = (f'{best.layer} with {best.rule.label}: recall@1 {best.recall_at_1:.3f} and mean '
           f'reciprocal rank {best.mean_reciprocal_rank:.3f} of {t} calibration pairs, each '
           f'held out once ({folds}-fold cross-validation over {len(trials)} candidates)'
           + (f'; next best {runner_up.layer} with {runner_up.rule.label} '
              f'({runner_up.recall_at_1:.3f}, {runner_up.mean_reciprocal_rank:.3f})'
              if runner_up else ''))
    mask.params = dict(mask.params, auto={'chosen_layer': best.layer,
                                          'chosen_rule': best.rule.label, 'why': why,
                                          'folds': folds,
                                          'trials': [tr.as_dict() for tr in trials]})
    return AutoTuneResult(mask, best, trials, why)


def _calibrate(queries: np.ndarray, true_indices: np.ndarray, db: ReferenceDatabase,
               rule: Rule, calibration: Mapping[str, Any]) -> FeatureMask:
    return calibrate_against_database(queries, true_indices, db, delta=rule.delta,
                                      delta_mode=rule.delta_mode, stop_rule=rule.stop_rule,
                                      **calibration)
