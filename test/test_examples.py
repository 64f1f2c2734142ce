"""examples/ against a replay, every part its own process, as a user runs them.

The demo route's reference bag becomes the database; ``fmap-vpr play`` replays the query bag;
``recognition_node`` runs with ``config/demo.yaml``; ``examples/nav_consumer.py`` subscribes
like a navigation stack and prints what it receives. A second recognition process in another
namespace gets the same frames: two cameras as two processes.
"""

import re
import signal
import sys
import time
from pathlib import Path

import pytest

from fmap_vpr.cli import main
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.ros.launcher import NodeProcess

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
PLACES = 40


@pytest.fixture(scope='module')
def demo(tmp_path_factory):
    root = tmp_path_factory.mktemp('demo_replay')
    for traverse in ('reference', 'query'):
        assert main(['convert', 'demo', traverse, str(root / traverse), '--num-places',
                     str(PLACES), '--no-progress']) == 0
    assert main(['build-db', '--bag', str(root / 'reference'), '--out', str(root / 'db.npz'),
                 '--quiet']) == 0
    return root


def test_nav_consumer_receives_matches_and_poses_from_two_cameras(demo, tmp_path):
    db = ReferenceDatabase.load(demo / 'db.npz')
    assert db.frame_id == 'map' and db.has_positions
    nodes = [NodeProcess('recognition_node', [
        '--params-file', str(REPO / 'config' / 'demo.yaml'), '-r', f'__ns:={ns}',
        '-r', 'image:=/camera/image_raw', '-p', f'reference_db:={demo / "db.npz"}',
        '-p', 'threshold:=1.0', '-p', 'relocalize_max_age:=10.0'], cwd=tmp_path)
        for ns in ('/cam1', '/cam2')]  # a loaded host may answer the service late
    # the first consumer also asks its node to relocalize once 3 poses arrived
    consumers = [NodeProcess('nav_consumer', command=[
        sys.executable, str(REPO / 'examples' / 'nav_consumer.py'), '--ns', ns, '--timeout',
        '20', *extra], cwd=tmp_path)
        for ns, extra in (('/cam1', ['--relocalize-after', '3']), ('/cam2', []))]
    try:
        for proc in nodes + consumers:
            proc.wait_for_line('ready:' if proc in nodes else 'listening:')
        # Both nodes subscribed before the first frame (with one, the other lost its
        # first 22 frames in a suite run).
        player = NodeProcess('player', command=[
            sys.executable, '-m', 'fmap_vpr.cli', 'play', str(demo / 'query'), '--rate', '0.5',
            '--topics', '/camera/image_raw', '--wait-for-subscribers', '60',
            '--min-subscribers', '2'], cwd=tmp_path)
        assert player.wait(timeout=300) == 0, player.output
        # The last answers are in once the consumers' output stops growing; then Ctrl-C
        # (their --timeout would wait 20 s more).
        seen, quiet_since = None, time.monotonic()
        while time.monotonic() - quiet_since < 3.0:
            now = [c.output.count('place_match stamp') for c in consumers]
            if now != seen:
                seen, quiet_since = now, time.monotonic()
            time.sleep(0.1)
        for consumer in consumers:
            consumer.send_signal(signal.SIGINT)
            assert consumer.wait(timeout=60) == 0, (consumer.output + nodes[0].output
                                                    + player.output)
    finally:
        for proc in nodes + consumers:
            proc.stop()
    for consumer in consumers:
        out = consumer.output
        matches = re.findall(r'place_match stamp (\S+) frame (\S+) best (\d+) \(recorded at '
                             r'(\S+) s, source frame (\d+)\) quality (\S+) accepted (\w+)', out)
        poses = re.findall(r'place_pose  stamp (\S+) frame (\S+) x (\S+) y (\S+) yaw (\S+) deg '
                           r'sigma_xy (\S+) m', out)
        # frames the nodes had no time for are dropped (counted in their diagnostics)
        assert PLACES // 2 <= len(matches) <= PLACES, out
        print(f'{len(matches)}/{PLACES} frames answered')
        assert all(frame == 'vpr_map' for _, frame, *_ in matches)
        # one pose per accepted match, same stamps; with threshold 1 the sequence rule
        # accepts most frames (not a best that just jumped)
        pose_of = {p[0]: p for p in poses}
        accepted_matches = [m for m in matches if m[6] == 'True']
        assert sorted(pose_of) == sorted(m[0] for m in accepted_matches)
        assert len(accepted_matches) >= len(matches) // 2, out
        for stamp, _, best, ref_stamp, source_frame, _, _ in accepted_matches:
            pose = pose_of[stamp]
            best = int(best)
            assert int(source_frame) == db.indices[best]
            assert float(ref_stamp) == pytest.approx(db.stamps[best], abs=1e-3)
            assert pose[1] == 'vpr_map'
            assert float(pose[2]) == pytest.approx(db.positions[best, 0], abs=0.01)
            assert float(pose[5]) >= 10.0  # position_sigma at least
        # the night route is the day route: most frames find their own place (+-2)
        found = [(round((float(m[0]) - 1e9) * 10), int(m[2])) for m in matches]
        near = sum(abs(best - frame) <= 2 for frame, best in found)
        assert near >= len(found) // 2, found
        assert (f'received {len(matches)} place_match and {len(accepted_matches)} place_pose'
                in out)
    # ~/relocalize sent the newest accepted estimate on initialpose: one of the poses
    out = consumers[0].output
    assert 'relocalize: success True: published on /cam1/initialpose' in out, out
    initial = re.findall(r'initialpose stamp (\S+) frame (\S+) x (\S+) y (\S+) yaw (\S+) deg '
                         r'sigma_xy (\S+) m', out)
    poses = {p[0]: p for p in re.findall(r'place_pose  stamp (\S+) frame (\S+) x (\S+) y '
                                         r'(\S+) yaw (\S+) deg sigma_xy (\S+) m', out)}
    assert len(initial) == 1 and initial[0] == poses[initial[0][0]]
    assert 'initialpose' not in consumers[1].output
