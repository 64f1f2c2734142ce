"""The ``feature_mask`` topic: a :class:`~fmap_vpr.mask.FeatureMask` as ``UInt8MultiArray``.

One 0/1 entry per map of the layer (1 = kept), ``layout.dim[0].label`` is
``"<backbone>/<layer>"`` (Filter Early, Match Late: ``"<backbone>/<filter layer>-><extraction
layer>"``, the entries being the filter layer's maps) and ``layout.dim[0].size`` the number
of maps. A second dimension of size 1 labelled ``"database <fingerprint>"`` names the
reference database the mask was calibrated against (optional); one labelled
``"pooling <name>"`` the pooling it was calibrated on (absent: the paper's ``pool5``).
"""

from __future__ import annotations

import numpy as np
from std_msgs.msg import MultiArrayDimension, UInt8MultiArray

from fmap_vpr.errors import FmapVprError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pooling import REFERENCE_POOLING

#: Label prefix of the dimension that names the mask's reference database.
DATABASE_LABEL = 'database '
#: Label prefix of the dimension that names the mask's pooling (absent: pool5).
POOLING_LABEL = 'pooling '


def mask_to_msg(mask: FeatureMask) -> UInt8MultiArray:
    """Encode ``mask`` for the ``feature_mask`` topic."""
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=mask.label, size=int(mask.num_maps),
                                          stride=int(mask.num_maps))]
    if mask.database_fingerprint:
        msg.layout.dim.append(MultiArrayDimension(
            label=f'{DATABASE_LABEL}{mask.database_fingerprint}', size=1, stride=1))
    if mask.pooling != REFERENCE_POOLING:
        msg.layout.dim.append(MultiArrayDimension(
            label=f'{POOLING_LABEL}{mask.pooling}', size=1, stride=1))
    msg.layout.data_offset = 0
    msg.data = mask.as_bool().astype(np.uint8).tobytes()
    return msg


def msg_to_mask(msg: UInt8MultiArray) -> FeatureMask:
    """Decode a ``feature_mask`` message; raise FmapVprError if it is malformed."""
    if len(msg.layout.dim) < 1:
        raise FmapVprError('feature mask message has no layout dimension')
    dim = msg.layout.dim[0]
    backbone, sep, layer = dim.label.partition('/')
    layer, arrow, extraction_layer = layer.partition('->')
    if not sep or not backbone or not layer:
        raise FmapVprError(f'feature mask label {dim.label!r} is not "<backbone>/<layer>"')
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    offset = int(msg.layout.data_offset)
    if data.size - offset != int(dim.size):
        raise FmapVprError(f'feature mask for {dim.label} has {data.size - offset} entries '
                           f'but its layout says {dim.size} maps')
    flags = data[offset:]
    if flags.size and flags.max() > 1:
        raise FmapVprError(f'feature mask for {dim.label} has entries other than 0/1')
    if not flags.any():
        raise FmapVprError(f'feature mask for {dim.label} keeps no map')
    database, pooling = None, REFERENCE_POOLING
    for extra in msg.layout.dim[1:]:
        if extra.label.startswith(DATABASE_LABEL):
            database = extra.label[len(DATABASE_LABEL):].strip() or None
        elif extra.label.startswith(POOLING_LABEL):
            pooling = extra.label[len(POOLING_LABEL):].strip()
    return FeatureMask.from_flags(backbone, layer, flags.astype(bool),
                                  extraction_layer=extraction_layer if arrow else None,
                                  database_fingerprint=database, pooling=pooling)
