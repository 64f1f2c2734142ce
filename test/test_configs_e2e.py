"""Every shipped config, run the way a user runs it, on a bag in its dataset's real format.

For each file in config/: a small dataset in its published layout (scripts/dataset_layouts.py:
positions at the dataset's real coordinates and rates, GPS slower than the camera), then
exactly what a user types (scripts/user_flow.py):

    fmap-vpr convert <kind> ... (reference and query)
    fmap-vpr build-db --bag REF --backbone mobilenet_v2 [--layer/--crop as the config checks]
    recognition_node --ros-args --params-file config/<file> -p reference_db:=DB -r image:=...
    calibration_node --ros-args --params-file config/<file> -p reference_db:=DB -r image:=...
    fmap-vpr echo /place_match
    fmap-vpr play QUERY ...

The only overrides are what a user must give: the database path and the camera topic (and,
for config/default.yaml, which is for any robot, where the robot's pose is). No test sets a
position source or topic: the configs' own are used. The calibration node's counts
(num_pairs, stride, skip_frames) are the shipped ones; what the fixtures shorten is noted
at each case (database sampling, traverse lengths). Checked: the mask file is written by
the calibration node, the recognition node takes the mask, and place_match answers with it.
Waits are on log lines with deadlines of 60-300 s, never on timings.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from fmap_vpr.mask import FeatureMask
from scripts.dataset_layouts import (
    camera_log_pair,
    nordland_pair,
    robotcar_pair,
    st_lucia_pair,
)
from scripts.user_flow import UserFlow, wait_until

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config'
QUIET = ['--no-progress']
#: Where the transcripts go (for a report): one JSON per config.
TRANSCRIPTS = 'transcripts'


@dataclass
class Case:
    """One config's user flow: datasets, conversions and what the run must show."""

    kind: str
    reference: list
    query: list
    db_args: list
    play_topics: list[str]
    play_rate: float
    node_args: list = field(default_factory=list)
    calibration_args: list = field(default_factory=list)
    #: patterns the calibration node's log must match (pairs used, rejections)
    expect_in_calibration: list[str] = field(default_factory=list)


def _cases(root: Path, shared: Path) -> dict[str, Case]:
    """The datasets (built once per session) and each config's commands."""
    cases = {}
    image = ['-r', 'image:=/camera/image_raw']

    # St Lucia: webcam_video.avi + fGPS.txt; the query's /gps/fix is a 1 Hz receiver stream
    # (--gps-rate 1: fGPS.txt is per frame, a live receiver is not). The reference is
    # converted with --skip 60 instead of the documented --skip 3 (66 rows, 40 m apart,
    # instead of 1301, to keep the test short); it still spans frames 0..3900 (calibration
    # frames' references and negative_frames 1000..3900). The query's first 215 frames are
    # 60 m off the route: the calibration frames 199 and 209 have no reference within 30 m.
    ref, query = st_lucia_pair(root / 'st_lucia', shared)
    cases['st_lucia.yaml'] = Case(
        'st-lucia', [ref, '--skip', '60', '--end', '3901'], [query, '--gps-rate', '1'],
        ['--layer', 'conv3', '--crop', '20,60'], ['/camera/image_raw', '/gps/fix'], 10.0,
        image, image,
        ['maps kept from 50 pairs', r'rejected: [1-9]\d* pairs beyond pair_tolerance'])

    # Oxford RobotCar: Bayer GBRG stereo/centre PNGs at 16 Hz, gps.csv 5 Hz, ins.csv 50 Hz,
    # 2.5 km east of the UTM origin. Reference --skip 3 as documented (70 rows); the
    # query's GPS drops out for 2 s: the frames inside are refused.
    ref, query = robotcar_pair(root / 'robotcar', shared)
    cases['oxford_robotcar.yaml'] = Case(
        'oxford-robotcar', [ref, '--skip', '3'], [query],
        ['--layer', 'conv3', '--crop', '20,60'], ['/camera/image_raw', '/gps/fix'], 5.0,
        image, image, ['maps kept from 50 pairs', r'[1-9]\d* frames in position gaps > 1 s'])

    # Nordland: images-NNNNN.png season folders, frame-aligned. The query is converted
    # whole (the node skips 2699 frames, then every 5th: 2700:5:2945); the reference
    # --start 2690 --end 3801 --skip 20 (56 rows; the documented run converts it whole):
    # each calibration frame has a row within 10 frames, and negatives 3700..5000 exist.
    summer, winter = nordland_pair(root / 'nordland', shared)
    cases['nordland.yaml'] = Case(
        'nordland', [summer, '--start', '2690', '--end', '3801', '--skip', '20'], [winter],
        ['--layer', 'conv3'], ['/camera/image_raw', '/ground_truth/pose'], 50.0,
        image, image, ['maps kept from 50 pairs'])

    # Gardens Point: the real dataset (day_right reference, night_right query), first 70
    # frames (calibration on 0..49 as shipped), shrunk to 160x120 (--resize).
    gp = shared / 'gardens_point'
    cases['gardens_point.yaml'] = Case(
        'gardens-point', [gp, '--sequence', 'day_right', '--end', '70', '--fps', '5',
                          '--resize', '160x120'],
        [gp, '--sequence', 'night_right', '--end', '70', '--fps', '5', '--resize',
         '160x120'], [], ['/camera/image_raw', '/ground_truth/pose'], 10.0, image,
        image, ['maps kept from 50 pairs'])

    # The demo route, rendered small (--render-size) and short (60 places).
    demo = ['--num-places', '60', '--render-size', '80x60', '--condition', 'night']
    cases['demo.yaml'] = Case(
        'demo', ['reference', *demo], ['query', *demo], [],
        ['/camera/image_raw', '/ground_truth/pose'], 10.0, image, image,
        ['maps kept from 50 pairs'])

    # default.yaml, any robot: image folders with a CSV of timestamp, x, y (the robot's map
    # frame, 10 Hz). The user says where the robot's pose is: -r position:=/ground_truth/pose.
    (ref_dir, ref_csv), (query_dir, query_csv) = camera_log_pair(root / 'camera_log', shared)
    cases['default.yaml'] = Case(
        'folder', [ref_dir, '--csv', ref_csv], [query_dir, '--csv', query_csv], [],
        ['/camera/image_raw', '/ground_truth/pose'], 20.0, image,
        [*image, '-r', 'position:=/ground_truth/pose'], ['maps kept from 50 pairs'])
    return cases


@pytest.fixture(scope='module')
def cases(shared_datasets, tmp_path_factory):
    return _cases(tmp_path_factory.mktemp('layouts'), shared_datasets)


def test_every_config_has_a_user_flow(cases):
    assert sorted(cases) == sorted(p.name for p in CONFIG.glob('*.yaml'))


@pytest.mark.parametrize('config', sorted(p.name for p in CONFIG.glob('*.yaml')))
def test_config_as_a_user_runs_it(config, cases, tmp_path):
    case = cases[config]
    flow = UserFlow(tmp_path / 'run')
    w = flow.workdir
    params = ['--params-file', CONFIG / config, '-p', f'reference_db:={w / "db.npz"}']
    with flow:
        flow.fmap_vpr('convert', case.kind, *case.reference[:1], w / 'ref_bag',
                      *case.reference[1:], *QUIET)
        flow.fmap_vpr('convert', case.kind, *case.query[:1], w / 'query_bag',
                      *case.query[1:], *QUIET)
        built = flow.fmap_vpr('build-db', '--bag', w / 'ref_bag', '--backbone',
                              'mobilenet_v2', *case.db_args, '--out', w / 'db.npz', '--quiet')
        flow.start('recognition', 'recognition_node',
                   ['--ros-args', *params, *case.node_args])
        flow.start('calibration', 'calibration_node',
                   ['--ros-args', *params, *case.calibration_args])
        # `fmap-vpr echo /place_match`, started lighter (without the CLI's torch import)
        flow.start('echo', 'python -m fmap_vpr.ros.echo', ['/place_match'])
        flow.wait_for('recognition', 'ready:')
        flow.wait_for('calibration', 'collecting')
        # Played in a loop, as a user leaves it running: the calibration node collects its
        # pairs in the first pass and calibrates; the recognition node then answers with
        # the mask on the frames that keep coming.
        player = flow.play(w / 'query_bag', rate=case.play_rate, loop=True,
                           topics=case.play_topics)
        calibrated = flow.wait_for('calibration', 'calibrated', timeout=300)
        flow.wait_for('recognition', 'new feature mask', timeout=60)
        before = flow.count('echo', r'^\[')
        wait_until(lambda: flow.count('echo', r'^\[') > before + 1, 60,
                   'place_match answers after the mask')
        assert player.error is None, player.error
        codes = flow.close()
    (tmp_path.parent / TRANSCRIPTS).mkdir(exist_ok=True)
    (tmp_path.parent / TRANSCRIPTS / f'{config}.json').write_text(
        json.dumps(flow.transcript, indent=1))
    print('\n'.join(flow.transcript))
    assert codes['recognition'] == 0 and codes['calibration'] == 0, codes
    assert 'positions:' in built and 'no' not in built.split('positions:')[1][:4]
    calibration_log = flow.processes['calibration'].output
    for pattern in case.expect_in_calibration:
        assert re.search(pattern, calibration_log), (pattern, calibration_log[-3000:])
    mask_name = calibrated.split('written to ')[1].split(';')[0]
    mask = FeatureMask.load(w / mask_name)
    assert mask.backbone == 'mobilenet_v2' and 0 < mask.kept.size <= mask.num_maps
    assert len(mask.pair_stamps) == 50
    assert 'Traceback' not in calibration_log + flow.processes['recognition'].output
