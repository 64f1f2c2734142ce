"""torch on demand: a node that runs on OpenVINO starts without it and loads it afterwards.

``import torch`` takes about 3 s on a small robot computer, longer than everything else a
node does to start. A recognition node running OpenVINO from a warm model cache needs torch
only for its resize kernel (:func:`fmap_vpr.images.resize_image`), and until torch is there
the resize runs a numpy form of the same kernel, bit for bit. :func:`load_in_background`
imports torch in a daemon thread once the node is up; :func:`is_loaded` tells the resize
when it may switch.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

_lock = threading.Lock()
_loader: threading.Thread | None = None
_finished = threading.Event()  # the background import ended (loaded or failed)
#: Seconds the background import took (None until it finished).
load_seconds: float | None = None
#: What the background import raised (None: it did not fail).
load_error: BaseException | None = None


def is_loaded() -> bool:
    """Whether torch is imported completely (not just begun in some thread)."""
    if _loader is not None and not _finished.is_set():
        return False
    module = sys.modules.get('torch')
    if module is None:
        return False
    spec = getattr(module, '__spec__', None)
    return not getattr(spec, '_initializing', False)


def load_in_background(then: Callable[[], None] | None = None) -> threading.Thread | None:
    """Import torch in a daemon thread, then call ``then`` (in that thread); return it.

    Returns None when torch is loaded already (``then`` is called at once) or a load is
    under way. ``then`` is called also when the import failed: the error is kept in
    :data:`load_error`, and whoever needs torch later imports it and gets it too.
    """
    global _loader
    with _lock:
        if _loader is not None and not _finished.is_set():
            return None
        if is_loaded():
            if then is not None:
                then()
            return None
        _finished.clear()
        _loader = threading.Thread(target=_load, args=(then,), name='fmap_vpr-torch-import',
                                   daemon=True)
        _loader.start()
        return _loader


def _load(then: Callable[[], None] | None) -> None:
    global load_seconds, load_error
    start = time.monotonic()
    try:
        import torch
        import torch.nn.functional  # noqa: F401
    except BaseException as exc:  # noqa: BLE001 - kept for whoever needs torch
        load_error = exc
    else:
        load_seconds = time.monotonic() - start
    finally:
        _finished.set()
    if then is not None:
        then()
