"""Self-tuning calibration picks what the calibration pairs show (and only them)."""

import numpy as np
import pytest

from fmap_vpr.autotune import DEFAULT_RULES, Rule, choose_calibration
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError

N, T = 60, 20


def _traverses(seed=0):
    """Two layers of 60 places: 'good' carries the place in 6 of its 10 maps, while maps
    6..9 carry a strong condition change (large, query-only); 'noise' carries nothing."""
    rng = np.random.default_rng(seed)
    place = rng.random((N, 10, 5))
    good_ref = place.copy()
    good_query = place + 0.05 * rng.random((N, 10, 5))
    good_ref[:, 6:] = rng.random((N, 4, 5)) * 0.2
    good_query[:, 6:] = 5.0 + rng.random((N, 4, 5))  # appearance change: filter these
    noise_ref, noise_query = rng.random((N, 8, 5)), rng.random((N, 8, 5))
    meta = {'backbone': 'mobilenet_v2', 'layer': 'noise', 'num_maps': 8}
    db = ReferenceDatabase(noise_ref, meta, other_layers={'good': good_ref})
    return db, {'noise': noise_query, 'good': good_query}


def test_chooses_the_informative_layer_and_a_filtering_rule():
    db, queries = _traverses()
    frames = np.arange(T) * 3          # calibration frames 0, 3, ..., 57 of the query
    truth = np.abs(np.arange(N)[None] - frames[:, None]) <= 1
    result = choose_calibration({k: v[frames] for k, v in queries.items()}, db, frames,
                                truth, window=2, exclusion=3, seed=0)
    assert result.chosen.layer == 'good'
    assert result.chosen.rule.stop_rule != 'none' and result.chosen.recall_at_1 == 1.0
    assert set(result.mask.kept.tolist()) <= set(range(6))  # the changed maps are gone
    assert result.mask.layer == 'good' and result.mask.num_maps == 10
    by = {(tr.layer, tr.rule.label): tr for tr in result.trials}
    assert len(by) == 2 * len(DEFAULT_RULES)
    assert by[('good', 'all maps')].recall_at_1 < 0.5   # swamped by the changed maps
    assert by[('noise', 'all maps')].recall_at_1 < 0.3
    auto = result.mask.params['auto']
    assert auto['chosen_layer'] == 'good' and 'cross-validation' in auto['why']
    assert len(auto['trials']) == 2 * len(DEFAULT_RULES)


def test_no_filtering_wins_ties_and_errors_are_clear():
    rng = np.random.default_rng(2)
    place = rng.random((N, 6, 5))
    db = ReferenceDatabase(place, {'backbone': 'mobilenet_v2', 'layer': 'x', 'num_maps': 6})
    frames = np.arange(T) * 3
    truth = np.abs(np.arange(N)[None] - frames[:, None]) <= 1
    result = choose_calibration({'x': place[frames]}, db, frames, truth, window=2,
                                rules=(Rule('none'), Rule('reference', 'relative', 1.0)),
                                exclusion=3)
    # Identical traverses: every candidate is perfect; the simpler one is chosen.
    assert result.chosen.rule.label == 'all maps' and result.mask.kept.size == 6
    with pytest.raises(FmapVprError, match='at least 4 calibration pairs'):
        choose_calibration({'x': place[:3]}, db, frames[:3], truth[:3], window=2)
    with pytest.raises(FmapVprError, match='truth must be'):
        choose_calibration({'x': place[frames]}, db, frames, truth[:, :5], window=2)
    with pytest.raises(FmapVprError, match='holds layers x, not'):
        choose_calibration({'y': place[frames]}, db, frames, truth, window=2)


def test_a_memory_mapped_database_is_tuned_as_in_memory_without_a_masked_copy(tmp_path,
                                                                               monkeypatch):
    from fmap_vpr import pipeline
    from fmap_vpr.matching import StreamedRows

    db, queries = _traverses()
    db.save(tmp_path / 'db.npz')
    mapped = ReferenceDatabase.load(tmp_path / 'db.npz', mmap=True)
    assert mapped.memory_mapped and mapped.for_layer('good').memory_mapped
    frames = np.arange(T) * 3
    truth = np.abs(np.arange(N)[None] - frames[:, None]) <= 1
    args = ({k: v[frames] for k, v in queries.items()},)
    want = choose_calibration(*args, db, frames, truth, window=2, exclusion=3, seed=0)
    streamed = []
    real = pipeline.Matcher

    def matcher(references, *a, **k):  # every matcher of the mapped run streams its rows
        streamed.append(isinstance(references, StreamedRows))
        return real(references, *a, **k)

    monkeypatch.setattr(pipeline, 'Matcher', matcher)
    got = choose_calibration(*args, mapped, frames, truth, window=2, exclusion=3, seed=0)
    assert streamed and all(streamed)
    assert [tr.as_dict() for tr in got.trials] == [tr.as_dict() for tr in want.trials]
    assert got.mask.kept.tolist() == want.mask.kept.tolist() and got.why == want.why
