"""The nodes' worker thread: a one-slot buffer where the newest item replaces the older one.

Subscription callbacks only :meth:`NewestItemWorker.submit` and return, so the executor keeps
receiving while the network runs; the worker processes the newest item. An item replaced
before the worker took it is counted as ``dropped``, so every item is accounted for:
``submitted = processed + dropped + rejected + failed (+ skipped by the processor)`` plus
at most two not yet counted (one waiting in the slot, one being processed). The processing
function raises :class:`~fmap_vpr.errors.FmapVprError` for bad input (``rejected``) and
anything else for a fault (``failed``); either way the reason is kept, logged by the
caller's ``on_problem``, and the worker goes on.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from fmap_vpr.errors import FmapVprError

#: Outcome counters of a worker.
COUNTERS = ('submitted', 'processed', 'dropped', 'rejected', 'failed')


class NewestItemWorker:
    """Process the newest submitted item on a thread; count what happened to every item.

    ``process(item, received)`` (``received``: monotonic time of the submit) returns True
    when it processed the item, False when it skipped it on purpose (counted by the caller).
    ``on_problem(kind, message)`` is called with ``'rejected'`` or ``'failed'``.
    """

    def __init__(self, process: Callable[[Any, float], bool], name: str,
                 on_problem: Callable[[str, str], None] | None = None) -> None:
        """Start the thread (a daemon, so a forgotten worker never blocks exit)."""
        self._process = process
        self._on_problem = on_problem
        self._cond = threading.Condition()
        self._slot: tuple[Any, float] | None = None
        self._busy = False
        self._stopping = False
        self.counts = dict.fromkeys(COUNTERS, 0)
        self.last_problem = ''
        self.last_problem_time: float | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: Any) -> None:
        """Hand over ``item``; an item still waiting is dropped (counted)."""
        with self._cond:
            self.counts['submitted'] += 1
            if self._slot is not None:
                self.counts['dropped'] += 1
            self._slot = (item, time.monotonic())
            self._cond.notify()

    def snapshot(self) -> dict[str, int]:
        """Return a copy of the counters."""
        with self._cond:
            return dict(self.counts)

    @property
    def idle(self) -> bool:
        """Return True when nothing waits and nothing is being processed."""
        with self._cond:
            return self._slot is None and not self._busy

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the thread after the item in flight (the waiting one is left)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=timeout)

    @property
    def stopping(self) -> bool:
        """Return True once :meth:`stop` was called."""
        return self._stopping

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stopping:
                    self._cond.wait()
                if self._stopping or self._slot is None:
                    return
                (item, received), self._slot = self._slot, None
                self._busy = True
            outcome, message = 'processed', ''
            try:
                if not self._process(item, received):
                    outcome = ''
            except FmapVprError as exc:
                outcome, message = 'rejected', str(exc)
            except Exception as exc:  # noqa: BLE001 - a fault must not end the worker
                outcome = 'failed'
                message = f'{type(exc).__name__}: {exc}'
                frame = traceback.extract_tb(exc.__traceback__)[-1:]
                if frame:
                    message += f' (at {frame[0].filename}:{frame[0].lineno})'
            with self._cond:
                self._busy = False
                if outcome:
                    self.counts[outcome] += 1
                if message:
                    self.last_problem, self.last_problem_time = message, time.monotonic()
            if message and self._on_problem is not None and not self._stopping:
                self._on_problem(outcome, message)
