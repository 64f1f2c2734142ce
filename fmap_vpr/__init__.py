"""fmap_vpr: visual place recognition with Feature Map Filtering (Hausler et al., ACRA 2018).

The core library is ROS-free; ``fmap_vpr.ros`` holds the thin ROS 2 node adapters.
"""

import os as _os

__version__ = '0.1.0'

# Robots share their cores with other processes. OpenMP worker threads that spin while they
# wait make torch 30-60x slower when other processes use the cores (measured here: 820 ms
# instead of 17 ms per frame); wait passively unless the user chose a policy. This must be
# set before torch is first imported.
_os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

from fmap_vpr.calibration import CalibrationResult, calibrate  # noqa: E402
from fmap_vpr.matching import Matcher, match  # noqa: E402
from fmap_vpr.pooling import flatten_descriptors, pool5  # noqa: E402

__all__ = ['CalibrationResult', 'Matcher', 'calibrate', 'flatten_descriptors', 'match',
           'pool5', '__version__']
