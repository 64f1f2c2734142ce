"""Every writer survives SIGKILL: a process killed in the middle of a write leaves the old file.

For each writer (feature mask, reference database, JSON report, rosbag2 bag in both
storages) a first version is written; a child process then writes a second version and is
stopped at a point inside the write (half of the data written, or just before the rename)
and killed with SIGKILL. The first version must still be there, byte for byte, and load;
an unhindered child then replaces it.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fmap_vpr.bags import messages as m
from fmap_vpr.bags import read_bag_frames
from fmap_vpr.bags.writer import BagWriter
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.fileio import write_text_atomic
from fmap_vpr.mask import FeatureMask


def write_version(kind: str, target: Path, value: int) -> None:
    """Write version ``value`` (1 or 2) of one artefact with the package's writer."""
    if kind == 'mask':
        flags = np.arange(96) % (value + 1) == 0
        FeatureMask.from_flags('mobilenet_v2', 'features.11.conv.0', flags).save(target)
    elif kind == 'json':
        write_text_atomic(target, json.dumps({'version': value, 'rows': list(range(5000))}))
    elif kind == 'db':
        rng = np.random.default_rng(value)
        ReferenceDatabase(rng.random((40, 96, 5)).astype(np.float32),
                          {'backbone': 'mobilenet_v2', 'layer': 'features.11.conv.0'}
                          ).save(target)
    else:  # a bag: mcap or sqlite3
        with BagWriter(target, storage=kind, overwrite=True) as bag:
            bag.add_topic(m.IMAGE_TOPIC, m.IMAGE)
            for k in range(10):
                image = np.full((24, 32, 3), 20 * value + k, np.uint8)
                bag.write(m.IMAGE_TOPIC, (k + 1) * 10**8, m.image_msg(image, (k + 1) * 10**8))


#: The child: stops inside the write at ``where``, then writes version 2 (and is killed).
CHILD = r'''
import sys, time
kind, target, where = sys.argv[1:4]

def block():
    print('BLOCKED', flush=True)
    time.sleep(120)

def block_at_call(owner, name, call):
    original, calls = getattr(owner, name), []
    def wrapper(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            block()
        return original(*args, **kwargs)
    setattr(owner, name, wrapper)

if where == 'rename':  # the data is complete and flushed in the temporary, not renamed
    import fmap_vpr.fileio as fileio
    block_at_call(fileio, 'fsync_path', 1)
elif kind in ('mask', 'json'):  # half of the text written
    import pathlib
    def half_write(self, text, encoding=None):
        with open(self, 'w', encoding=encoding) as f:
            f.write(text[:len(text) // 2])
            f.flush()
            block()
    pathlib.Path.write_text = half_write
elif kind == 'db':  # the second array of the .npz is being written
    import numpy.lib.format
    block_at_call(numpy.lib.format, 'write_array', 2)
else:  # the sixth of ten images
    from fmap_vpr.bags.writer import BagWriter
    block_at_call(BagWriter, 'write', 6)
from test_atomic_writes import write_version
write_version(kind, target, 2)
'''

KINDS = {'mask': 'mask.json', 'json': 'report.json', 'db': 'db.npz', 'mcap': 'bag_mcap',
         'sqlite3': 'bag_sqlite3'}


def _killed_while_writing(kind: str, target: Path, where: str) -> None:
    here = Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(here.parent), str(here)]))
    child = subprocess.Popen([sys.executable, '-c', CHILD, kind, str(target), where],
                             stdout=subprocess.PIPE, text=True, env=env)
    try:
        line = child.stdout.readline()  # returns once the child is inside the write
        assert line.strip() == 'BLOCKED', f'the child ended without reaching {where!r}'
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL


def _digest(path: Path) -> str:
    files = sorted(path.rglob('*')) if path.is_dir() else [path]
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


def _version(kind: str, target: Path) -> int:
    """Which version ``target`` holds, read back with the package's own readers."""
    if kind == 'mask':
        kept = FeatureMask.load(target).kept
        return {tuple(np.flatnonzero(np.arange(96) % (v + 1) == 0)): v
                for v in (1, 2)}[tuple(kept)]
    if kind == 'json':
        return json.loads(target.read_text())['version']
    if kind == 'db':
        db = ReferenceDatabase.load(target)
        return next(v for v in (1, 2) if np.array_equal(
            db.descriptors, np.random.default_rng(v).random((40, 96, 5)).astype(np.float32)))
    frames = list(read_bag_frames(target))
    assert len(frames) == 10
    return (int(frames[0].image[0, 0, 0])) // 20


@pytest.mark.parametrize('where', ['data', 'rename'])
@pytest.mark.parametrize('kind', sorted(KINDS))
def test_sigkill_in_the_middle_of_a_write_leaves_the_previous_file(kind, where, tmp_path):
    target = tmp_path / KINDS[kind]
    write_version(kind, target, 1)
    before = _digest(target)
    assert _version(kind, target) == 1
    _killed_while_writing(kind, target, where)
    assert _digest(target) == before, f'{kind}: the previous file changed'
    assert _version(kind, target) == 1
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != target.name]
    assert all(name.startswith(f'.{target.name}.') for name in leftovers), leftovers
    write_version(kind, target, 2)  # the next write goes through, beside the leftovers
    assert _version(kind, target) == 2
