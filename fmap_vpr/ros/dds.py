"""The shipped Fast DDS profile: shared memory large enough for whole camera images.

Fast DDS' built-in shared-memory segment (0.5 MB) cannot hold one 640x360 rgb8 frame, so
such frames fall back to fragmented UDP and a best-effort image stream loses many of them
between processes. ``fmap_vpr/data/fastdds_shm.xml`` (package data, also installed to
``share/fmap_vpr/config``) defines a 32 MB segment plus UDPv4 as the
default participant profile. :func:`apply_shm_profile` must run before ``rclpy.init``:
Fast DDS reads the profile file when the first participant is created. It leaves a user's
own Fast DDS configuration alone (profile file, built-in transports, discovery server).
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from dataclasses import dataclass
from pathlib import Path

PROFILE_NAME = 'fastdds_shm.xml'
PROFILE_VARIABLES = ('FASTDDS_DEFAULT_PROFILES_FILE', 'FASTRTPS_DEFAULT_PROFILES_FILE')


def shm_profile_path() -> Path:
    """Return the path of the shipped Fast DDS profile (package data ``fmap_vpr/data``).

    The same file is installed to ``share/fmap_vpr/config`` for ROS users;
    ``fmap-vpr dds-profile`` prints this path.
    """
    path = Path(__file__).resolve().parents[1] / 'data' / PROFILE_NAME
    if not path.is_file():
        raise FileNotFoundError(f'{PROFILE_NAME} not found at {path} (broken install?)')
    return path


@dataclass(frozen=True)
class DdsSetup:
    """What :func:`apply_shm_profile` decided: the profile in effect and why (for the log).

    ``profile`` is the profile file Fast DDS reads (ours or the user's; None: Fast DDS's
    own configuration), ``shipped`` whether it is the shipped one.
    """

    profile: Path | None
    shipped: bool
    reason: str


def apply_shm_profile(environ: MutableMapping[str, str] = os.environ) -> DdsSetup:
    """Point Fast DDS at the shipped shared-memory profile unless the user configured it.

    The user's configuration wins, and nothing is set, when ``environ`` has (non-empty) a
    profile file (``FASTDDS_DEFAULT_PROFILES_FILE`` or ``FASTRTPS_DEFAULT_PROFILES_FILE``),
    ``FASTDDS_BUILTIN_TRANSPORTS`` (e.g. ``LARGE_DATA``: our profile would replace those
    transports), ``ROS_DISCOVERY_SERVER`` (a discovery-server client has its own set-up) or
    an ``RMW_IMPLEMENTATION`` other than Fast DDS. Otherwise both profile variables are set
    to :func:`shm_profile_path`. Call it before ``rclpy.init`` (Fast DDS reads the file when
    the first participant is made); the nodes log :attr:`DdsSetup.reason`.
    """
    for name in PROFILE_VARIABLES:
        if environ.get(name) and Path(environ[name]).resolve() == shm_profile_path():
            return DdsSetup(shm_profile_path(), True, 'Fast DDS profile: the shipped '
                            f'shared-memory profile, already set ({name}={environ[name]})')
        if environ.get(name):
            return DdsSetup(Path(environ[name]), False,
                            f'Fast DDS profile: yours ({name}={environ[name]}); the shipped '
                            'shared-memory profile is not applied')
    rmw = environ.get('RMW_IMPLEMENTATION', '')
    if rmw and 'fastrtps' not in rmw and 'fastdds' not in rmw:
        return DdsSetup(None, False, f'RMW_IMPLEMENTATION={rmw}: the shipped Fast DDS '
                        'profile does not apply')
    for name, what in (('FASTDDS_BUILTIN_TRANSPORTS', 'Fast DDS\'s built-in transports as '
                        'you chose'), ('ROS_DISCOVERY_SERVER', 'a discovery-server client')):
        if environ.get(name):
            return DdsSetup(None, False, f'{name}={environ[name]}: {what}; the shipped '
                            'shared-memory profile is not applied (camera frames over 0.5 MB '
                            'between processes need a large SHM segment: '
                            'FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA or a profile of yours)')
    path = shm_profile_path()
    for name in PROFILE_VARIABLES:
        environ[name] = str(path)
    return DdsSetup(path, True, f'Fast DDS profile: the shipped shared-memory profile {path} '
                    '(32 MB segment + UDPv4); set FASTDDS_DEFAULT_PROFILES_FILE to use yours')
