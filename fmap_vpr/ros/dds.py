"""The shipped Fast DDS profile: shared memory large enough for whole camera images.

Fast DDS' built-in shared-memory segment (0.5 MB) cannot hold one 640x360 rgb8 frame, so
such frames fall back to fragmented UDP and a best-effort image stream loses many of them
between processes. ``config/fastdds_shm.xml`` (installed to ``share/fmap_vpr/config`` and
shipped as package data in ``fmap_vpr/data``) defines a 32 MB segment plus UDPv4 as the
default participant profile. :func:`apply_shm_profile` must run before ``rclpy.init``:
Fast DDS reads the profile file when the first participant is created.
"""

from __future__ import annotations

import os
from pathlib import Path

PROFILE_NAME = 'fastdds_shm.xml'
PROFILE_VARIABLES = ('FASTDDS_DEFAULT_PROFILES_FILE', 'FASTRTPS_DEFAULT_PROFILES_FILE')
_PACKAGE = 'fmap_vpr'


def shm_profile_path() -> Path:
    """Return the path of the shipped Fast DDS profile.

    Looks in the installed package data first (present both in a source checkout and in a
    colcon or pip install), then in ``config/`` of a source checkout, then in the package's
    ament share directory.
    """
    here = Path(__file__).resolve().parent  # fmap_vpr/ros
    candidates = [here.parent / 'data' / PROFILE_NAME,
                  here.parents[1] / 'config' / PROFILE_NAME]
    for path in candidates:
        if path.is_file():
            return path
    try:
        from ament_index_python import packages
        share = Path(packages.get_package_share_directory(_PACKAGE))
        path = share / 'config' / PROFILE_NAME
        candidates.append(path)
        if path.is_file():
            return path
    except (ImportError, LookupError, OSError):  # not installed in an ament prefix
        pass
    raise FileNotFoundError(f'{PROFILE_NAME} not found (looked in '
                            f'{", ".join(str(p) for p in candidates)})')


def apply_shm_profile(environ=os.environ) -> Path:
    """Point Fast DDS at the shipped shared-memory profile unless a profile is already set.

    If neither ``FASTDDS_DEFAULT_PROFILES_FILE`` nor ``FASTRTPS_DEFAULT_PROFILES_FILE`` is
    set (non-empty) in ``environ``, both are set to :func:`shm_profile_path`. Call it
    before ``rclpy.init``. Returns the profile file in effect (the user's, if one was set).
    """
    for name in PROFILE_VARIABLES:
        if environ.get(name):
            return Path(environ[name])
    path = shm_profile_path()
    for name in PROFILE_VARIABLES:
        environ[name] = str(path)
    return path
