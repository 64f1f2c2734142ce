"""Filter Early, Match Late (Hausler, Jacobson, Milford, IROS 2019), the authors' follow-up.

The calibration runs on an early (filter) layer with the follow-up's settings: per triplet
one hard negative (the reference 50 rows after the true one) plus four random ones, their
distances averaged; maps removed in more than 66% of the triplets are zeroed inside the
network. The descriptor is then read from a later (extraction) layer of that network, so
the reference database must be described with the same zeroed network.

Differences from the authors' code (documented): the greedy removal per triplet is this
package's (pooled descriptors of the filter layer, the chosen stop rule), not the authors'
re-run of the network per candidate map.
"""

from __future__ import annotations

from typing import Any

from numpy.typing import ArrayLike

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import calibrate_against_database

#: Maps removed in more than this fraction of the triplets are zeroed.
VOTE_FRACTION = 0.66
#: The hard negative: the reference this many rows after the true one.
HARD_NEGATIVE_OFFSET = 50
#: Negatives per triplet: the hard one and random ones; distances averaged.
NUM_NEGATIVES = 5


def calibrate_early(query_pooled: ArrayLike, true_indices: ArrayLike, db: ReferenceDatabase,
                    extraction_layer: str, **calibration: Any) -> FeatureMask:
    """Calibrate the filter layer (``db``'s layer) for matching at ``extraction_layer``.

    ``query_pooled`` are the calibration frames' descriptors at the filter layer. Returns
    the mask of the filter layer's kept maps, naming ``extraction_layer``.
    """
    if extraction_layer == db.layer:
        raise FmapVprError('Filter Early, Match Late needs an extraction layer after the '
                           f'filter layer {db.layer}')
    offset = min(HARD_NEGATIVE_OFFSET, max(1, len(db) // 2))
    settings = {'vote_rule': 'fraction', 'vote_fraction': VOTE_FRACTION,
                'num_negatives': NUM_NEGATIVES, 'hard_negative_offset': offset,
                **calibration}
    mask = calibrate_against_database(query_pooled, true_indices, db, **settings)
    mask.extraction_layer = extraction_layer
    mask.params = dict(mask.params, method='filter early, match late')
    return mask
