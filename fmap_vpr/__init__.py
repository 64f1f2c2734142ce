"""fmap_vpr: visual place recognition with Feature Map Filtering (Hausler et al., ACRA 2018).

The core library is ROS-free; ``fmap_vpr.ros`` holds the ROS 2 nodes.
"""

__version__ = '0.1.0'

from fmap_vpr.calibration import CalibrationResult, calibrate
from fmap_vpr.matching import Matcher, match
from fmap_vpr.pooling import flatten_descriptors, pool5
from fmap_vpr.sequence import SequenceMatcher, SequenceParams, match_sequence

__all__ = ['CalibrationResult', 'Matcher', 'SequenceMatcher', 'SequenceParams', 'calibrate',
           'flatten_descriptors', 'match', 'match_sequence', 'pool5', '__version__']
