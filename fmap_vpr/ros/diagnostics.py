"""Helpers for ``/diagnostics``: latency statistics, windowed rates and status messages.

Both nodes publish one ``DiagnosticStatus`` about once a second, named
``"<fully qualified node name>: <what>"`` (namespaced nodes do not collide) with
``hardware_id`` = the camera's frame id (from the image headers). Rates are over the last
:data:`RATE_WINDOW_S` seconds, not lifetime totals, so a node that recovers from a burst
reports OK again.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

if TYPE_CHECKING:
    from builtin_interfaces.msg import Time
    from rclpy.node import Node

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
#: Seconds of history behind the windowed rates.
RATE_WINDOW_S = 10.0


class LatencyStats:
    """Mean and 95th percentile of the last ``window`` latencies (seconds)."""

    def __init__(self, window: int = 200) -> None:
        """Keep at most ``window`` samples."""
        self._samples: deque[float] = deque(maxlen=int(window))

    def add(self, seconds: float) -> None:
        """Record one latency."""
        self._samples.append(float(seconds))

    def __len__(self) -> int:
        """Return the number of samples held."""
        return len(self._samples)

    @property
    def mean(self) -> float:
        """Return the mean latency, NaN without samples."""
        return float(np.mean(self._samples)) if self._samples else float('nan')

    @property
    def p95(self) -> float:
        """Return the 95th-percentile latency, NaN without samples."""
        return float(np.percentile(self._samples, 95)) if self._samples else float('nan')


class RateWindow:
    """Rates of monotonically increasing counters over the last ``window_s`` seconds.

    :meth:`sample` records the counters (e.g. once per diagnostics message); :meth:`rates`
    gives each counter's increase per second between the oldest sample within the window
    and the newest, and :meth:`increase` the increases themselves.
    """

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        """Keep samples of the last ``window_s`` seconds (at least two samples)."""
        self.window_s = float(window_s)
        self._samples: deque[tuple[float, dict[str, float]]] = deque()

    def sample(self, counts: Mapping[str, float], now: float | None = None) -> None:
        """Record the counters at ``now`` (default: the monotonic clock)."""
        now = time.monotonic() if now is None else float(now)
        self._samples.append((now, {k: float(v) for k, v in counts.items()}))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window_s:
            self._samples.popleft()

    @property
    def span_s(self) -> float:
        """Return the seconds between the oldest and the newest sample held."""
        if len(self._samples) < 2:
            return 0.0
        return self._samples[-1][0] - self._samples[0][0]

    def increase(self) -> dict[str, float]:
        """Return each counter's increase over the window (0 with fewer than 2 samples)."""
        if len(self._samples) < 2:
            return {k: 0.0 for k in (self._samples[-1][1] if self._samples else {})}
        (_, old), (_, new) = self._samples[0], self._samples[-1]
        return {k: v - old.get(k, 0.0) for k, v in new.items()}

    def rates(self) -> dict[str, float]:
        """Return each counter's increase per second over the window (NaN when empty)."""
        span = self.span_s
        return {k: (v / span if span > 0 else float('nan'))
                for k, v in self.increase().items()}


def make_status(name: str, hardware_id: str, level: bytes | int, message: str,
                values: dict[str, Any]) -> DiagnosticStatus:
    """Build a ``DiagnosticStatus``; ``values`` become string key/value pairs.

    ``level`` is :data:`OK`, :data:`WARN` or :data:`ERROR` (bytes, as in the message) or an
    int.
    """
    status = DiagnosticStatus()
    status.level = level if isinstance(level, bytes) else bytes([int(level)])
    status.name = name
    status.hardware_id = hardware_id
    status.message = message
    status.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    return status


def make_array(stamp: Time, *statuses: DiagnosticStatus) -> DiagnosticArray:
    """Wrap statuses in a stamped ``DiagnosticArray``."""
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = list(statuses)
    return msg


def status_name(node: Node, what: str) -> str:
    """Return the status name ``"<fully qualified node name>: <what>"``."""
    return f'{node.get_fully_qualified_name()}: {what}'


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    """Return the key/value pairs of a status as a dict (for tests and tools)."""
    return {kv.key: kv.value for kv in status.values}


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return 'nan' if value != value else f'{value:.6g}'
    return str(value)
