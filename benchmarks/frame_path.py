"""CPU per frame of recognition_node's frame path, default (sequence) rule vs single frames.

In-process, without DDS: a RecognitionNode with config/default.yaml (one network thread), a
Gardens Point day_left database and a mask calibrated on day_right 0:50 (so frames are
accepted and the rule's checks run), fed day_right frames 50..199 straight into its frame
callback; thread CPU per frame, the two rules alternated ``--reps`` times (their ratio is the
figure: the host's speed drifts between runs). ``--profile`` prints cProfile's top entries
of one run of each. The 60 Hz end-to-end figures are `benchmarks/run.py --only default-rule`.

    python -m benchmarks.frame_path [--frames 300] [--reps 5] [--profile] [--out DIR]
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import os
import pstats
import time
from pathlib import Path

import numpy as np
import rclpy
import torch  # loaded before the nodes start: the steady state (torch resize)
import yaml
from builtin_interfaces.msg import Time
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from fmap_vpr import cli
from fmap_vpr.images import list_images, read_image
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.recognition_node import RecognitionNode

REPO = Path(__file__).resolve().parents[1]
GP = Path(os.environ.get('FMAP_VPR_SHARED', REPO.parent / 'shared')) / 'datasets' / \
    'gardens_point'


def inputs(out: Path) -> tuple[Path, Path]:
    """Build (once) the database and the calibrated mask."""
    out.mkdir(parents=True, exist_ok=True)
    db, mask = out / 'db.npz', out / 'mask.yaml'
    if not db.is_file():
        assert cli.main(['build-db', '--images', str(GP / 'day_left'), '--out', str(db),
                         '--quiet', '--threads', '1']) == 0
    if not mask.is_file():
        assert cli.main(['calibrate', '--db', str(db), '--query', str(GP / 'day_right'),
                         '--calibration', '0:50', '--out', str(mask), '--threads', '1',
                         '--quiet']) == 0
    return db, mask


def run(db: Path, mask: Path, sequence_length: int, frames: list[np.ndarray], count: int,
        profile: bool) -> tuple[float, cProfile.Profile | None, list[int]]:
    """Return the thread CPU ms per frame of one node, its profile, GC passes per generation."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '0')))
    base = yaml.safe_load((REPO / 'config' / 'default.yaml').read_text())['/**'][
        'ros__parameters']
    params = {**base, 'reference_db': str(db), 'mask_file': str(mask),
              'sequence_length': sequence_length, 'num_threads': 1}
    node = RecognitionNode(context=ctx, parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items() if v is not None and v != []])
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    deadline = time.monotonic() + 60
    while node._slots.take() is None or not node.prepared:  # the mask is loaded
        executor.spin_once(timeout_sec=0.1)
        if time.monotonic() > deadline:
            raise RuntimeError('the node did not load its mask within 60 s')
    msgs = [rgb_to_image(frames[i % len(frames)]) for i in range(count)]
    for i, m in enumerate(msgs[:20]):  # warm up
        m.header.stamp = Time(sec=1000 + i)
        node._process_frame(m, time.monotonic())
    for i, m in enumerate(msgs):  # stamps go on increasing: one stream
        m.header.stamp = Time(sec=2000 + i)
    prof = cProfile.Profile() if profile else None
    gc0 = [g['collections'] for g in gc.get_stats()]
    c0 = time.thread_time()
    if prof is not None:
        prof.enable()
    for m in msgs:
        node._process_frame(m, time.monotonic())
    if prof is not None:
        prof.disable()
    cpu = (time.thread_time() - c0) / count * 1e3
    passes = [g['collections'] - b for g, b in zip(gc.get_stats(), gc0)]
    executor.remove_node(node)
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    return cpu, prof, passes


def main() -> int:
    """Print the CPU per frame of both rules per repetition and the median ratio."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=300)
    parser.add_argument('--reps', type=int, default=5)
    parser.add_argument('--profile', action='store_true')
    parser.add_argument('--out', default='out/frame_path')
    args = parser.parse_args()
    torch.set_num_threads(1)
    db, mask = inputs(Path(args.out))
    frames = [read_image(p) for p in list_images(GP / 'day_right')[50:200]]
    ratios = []
    for rep in range(args.reps):
        (seq, _, seq_gc), (single, _, single_gc) = (run(db, mask, n, frames, args.frames,
                                                         False) for n in (10, 0))
        ratios.append(seq / single)
        print(f'rep {rep}: CPU ms per frame: sequence rule {seq:.2f}, single-frame rule '
              f'{single:.2f}: x{seq / single:.3f}; GC passes per generation in '
              f'{args.frames} frames: {seq_gc} / {single_gc}', flush=True)
    print(f'median ratio x{np.median(ratios):.3f} over {args.reps} repetitions')
    if args.profile:
        for n in (10, 0):
            prof = run(db, mask, n, frames, args.frames, True)[1]
            assert prof is not None
            text = io.StringIO()
            pstats.Stats(prof, stream=text).sort_stats('cumulative').print_stats(25)
            print(f'--- sequence_length {n}\n{text.getvalue()}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
