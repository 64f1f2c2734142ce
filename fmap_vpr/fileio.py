"""Small file helpers: atomic writes so that a crash never leaves a half-written file.

Every writer of the package (masks, databases, JSON reports, bags, caches) writes to a
hidden temporary beside its target (``.NAME.*.tmp``, ``.NAME.partial-*``), flushes it to disk
and renames it over the target in one system call: a process killed at any moment (even
SIGKILL) leaves either the previous file or the new one. A kill can leave the hidden
temporary behind; it is never read and may be deleted.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

#: ``renameat2`` flag: swap two paths atomically (Linux >= 3.15, glibc >= 2.28).
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def fsync_path(path: str | os.PathLike[str]) -> None:
    """Flush a file or directory to disk (best effort on file systems without dir fsync)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = '') -> Iterator[Path]:
    """Yield a temporary path beside ``path``; flush it and rename it over ``path`` on success.

    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix=suffix + '.tmp',
                               dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates 0600 files; give the result the usual umask-based permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        fsync_path(tmp)
        os.replace(tmp, path)
        fsync_path(path.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding='utf-8')


@functools.cache
def _renameat2() -> Callable[..., int] | None:
    """Return libc's ``renameat2``, looked up once (None where there is none)."""
    libc_name = ctypes.util.find_library('c')
    if libc_name is None:
        return None
    return getattr(ctypes.CDLL(libc_name, use_errno=True), 'renameat2', None)


def _exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` in one system call; False where the system cannot."""
    renameat2 = _renameat2()
    if renameat2 is None:
        return False
    return renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b),
                     _RENAME_EXCHANGE) == 0


def replace_directory(built: str | os.PathLike[str], target: str | os.PathLike[str],
                      scratch: str | os.PathLike[str]) -> None:
    """Move the finished directory ``built`` to ``target``, replacing an existing one.

    Where ``target`` exists the two are exchanged atomically (``renameat2``), so ``target``
    names a complete directory at every moment; the old one ends at ``built`` for the
    caller to remove. Without ``renameat2`` the old one is first moved into ``scratch``.
    """
    built, target = Path(built), Path(target)
    if not target.exists():
        os.replace(built, target)
    elif not _exchange(built, target):
        os.replace(target, Path(scratch) / '.replaced')
        os.replace(built, target)
    fsync_path(target.parent)
