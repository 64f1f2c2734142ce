"""Soak (opt-in, ``make soak``): a recognition_node process under twice the rate it sustains.

``fmap-vpr play --loop`` replays Gardens Point night frames at twice the node's measured
sustainable rate for ``FMAP_VPR_SOAK_S`` seconds (default 180). Every few seconds the test
samples the node's resident memory (``/proc``) and its ``/diagnostics``. It prints the
figures and checks that memory stays flat (no growth beyond start-up noise), that the
node answers all along, and that every frame it received is accounted for:
``frames_in = processed + dropped + rejected + failed + waiting_for_mask`` (+ at most two
when sampled: one waiting, one being processed; exactly once the player stops).
"""

import os
import signal
import sys
import time
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node

from fmap_vpr.cli import main
from fmap_vpr.ros.diagnostics import status_values
from fmap_vpr.ros.launcher import NodeProcess

from node_testing import executor_with, spin_until

# Opt-in (make soak); slow too, so that `-m "not slow"` (which replaces addopts' -m) skips it.
pytestmark = [pytest.mark.soak, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]
SOAK_S = float(os.environ.get('FMAP_VPR_SOAK_S', '180'))
FPS = 10.0
#: Allowed resident-memory growth from the first sample after warm-up to the last (MiB).
RSS_GROWTH_MIB = 64


def _rss_mib(pid: int) -> float:
    with open(f'/proc/{pid}/status', encoding='ascii') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
    raise RuntimeError('no VmRSS')


def _counts(values: dict) -> dict:
    keys = ('frames_in', 'processed', 'dropped', 'rejected', 'failed', 'waiting_for_mask')
    return {k: int(values[k]) for k in keys}


def test_soak_at_twice_the_sustainable_rate(shared_datasets, tmp_path, context):
    gp = shared_datasets / 'gardens_point'
    assert main(['convert', 'gardens-point', str(gp), str(tmp_path / 'night'), '--sequence',
                 'night_right', '--fps', str(FPS), '--no-progress']) == 0
    assert main(['convert', 'gardens-point', str(gp), str(tmp_path / 'day'), '--sequence',
                 'day_right', '--fps', str(FPS), '--no-progress']) == 0
    assert main(['build-db', '--bag', str(tmp_path / 'day'), '--out', str(tmp_path / 'db.npz'),
                 '--quiet']) == 0
    node = NodeProcess('recognition_node', [
        '--params-file', str(REPO / 'config' / 'gardens_point.yaml'),
        '-r', 'image:=/camera/image_raw', '-p', f'reference_db:={tmp_path / "db.npz"}',
        '-p', 'diagnostics_period:=1.0'], cwd=tmp_path)
    client = Node('soak_probe', context=context)
    diags = []
    client.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.extend(
        s for s in m.status if 'recognition_node' in s.name), 50)

    def play(rate, seconds):
        player = NodeProcess('player', command=[
            sys.executable, '-m', 'fmap_vpr.cli', 'play', str(tmp_path / 'night'), '--loop',
            '--rate', f'{rate:g}', '--topics', '/camera/image_raw', '--wait-for-subscribers',
            '60'])
        player.wait_for_line('playing')
        return player, time.monotonic() + seconds

    samples = []
    with executor_with(context, client) as ex:
        try:
            node.wait_for_line('ready:')
            # 1. the sustainable rate: processed frames per second at 9x the bag rate (90 Hz: more
            # than a node on 2 cores keeps up with)
            player, until = play(9.0, 15)
            spin_until(ex, lambda: time.monotonic() > until, timeout=60, what='probe')
            player.send_signal(signal.SIGINT)
            player.wait()
            spin_until(ex, lambda: bool(diags), what='diagnostics')
            sustained = float(status_values(diags[-1])['processed_rate_hz'])
            assert sustained > 0, status_values(diags[-1])
            rate = 2 * sustained / FPS
            # 2. the soak at twice that
            start = _counts(status_values(diags[-1]))
            player, until = play(rate, SOAK_S)
            while time.monotonic() < until:
                n = len(diags)
                spin_until(ex, lambda n=n: len(diags) > n, what='diagnostics')
                values = status_values(diags[-1])
                samples.append((time.monotonic(), _rss_mib(node.pid), _counts(values),
                                float(values['processed_rate_hz'])))
                counts = samples[-1][2]
                in_flight = counts['frames_in'] - sum(v for k, v in counts.items()
                                                      if k != 'frames_in')
                assert 0 <= in_flight <= 2, counts
            player.send_signal(signal.SIGINT)
            player.wait()
            # settle: two diagnostics in a row with the same counts and nothing in flight
            def settled():
                if len(diags) < 2:
                    return False
                a, b = (_counts(status_values(d)) for d in diags[-2:])
                return a == b and b['frames_in'] == sum(v for k, v in b.items()
                                                        if k != 'frames_in')
            n = len(diags)
            spin_until(ex, lambda: len(diags) > n + 1 and settled(), timeout=60,
                       what='the node to settle after the player stopped')
            final = _counts(status_values(diags[-1]))
        finally:
            node.stop()
    warm = samples[len(samples) // 10]
    last = samples[-1]
    received = final['frames_in'] - start['frames_in']
    processed = final['processed'] - start['processed']
    dropped = final['dropped'] - start['dropped']
    print(f'\nsoak: {SOAK_S:.0f} s at {rate * FPS:.1f} Hz (twice the sustained '
          f'{sustained:.1f} Hz): {received} frames in, {processed} processed, {dropped} '
          f'dropped, {final["rejected"] - start["rejected"]} rejected, '
          f'{final["failed"] - start["failed"]} failed; resident memory {samples[0][1]:.0f} MiB '
          f'at start, {warm[1]:.0f} MiB after warm-up, {last[1]:.0f} MiB at the end '
          f'(max {max(s[1] for s in samples):.0f}); processed rate '
          f'{min(s[3] for s in samples[1:]):.1f}..{max(s[3] for s in samples):.1f} Hz')
    assert final['frames_in'] == sum(v for k, v in final.items() if k != 'frames_in')
    assert final['rejected'] == final['failed'] == 0
    assert dropped > 0 and processed > 0  # it was overloaded and kept answering
    assert all(s[3] > 0 for s in samples[1:])
    assert last[1] - warm[1] < RSS_GROWTH_MIB, [round(s[1]) for s in samples]
