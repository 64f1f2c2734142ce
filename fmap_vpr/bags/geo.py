"""GPS to local metric coordinates: a local east-north-up plane around a fixed origin."""

from __future__ import annotations

from fmap_vpr.errors import FmapVprError
from fmap_vpr.geo import enu_from_latlon

__all__ = ['enu_from_latlon', 'parse_origin']


def parse_origin(text: str) -> tuple[float, float]:
    """Parse ``'LAT,LON'`` (decimal degrees) as given to ``--origin``."""
    try:
        lat, lon = (float(v) for v in text.split(','))
    except ValueError:
        raise FmapVprError(f'--origin expects LAT,LON in decimal degrees, got {text!r}') from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise FmapVprError(f'--origin {text!r} is not a valid latitude,longitude')
    return lat, lon
