import argparse
import json

import pytest

from fmap_vpr.bags import bag_info, read_bag_frames
from fmap_vpr.bags.cli import add_subcommands
from fmap_vpr.errors import FmapVprError


def _parser():
    parser = argparse.ArgumentParser(prog='fmap-vpr')
    add_subcommands(parser.add_subparsers(dest='command', required=True))
    return parser


def _run(*argv):
    args = _parser().parse_args([str(a) for a in argv])
    return args.func(args)


def test_convert_and_play_cli(shared_datasets, tmp_path, capsys):
    out = tmp_path / 'winter'
    assert _run('convert', 'nordland', shared_datasets / 'nordland_tiny', out, '--sequence',
                'winter', '--start', 20, '--end', 60, '--skip', 2, '--image-format', 'png',
                '--fps', 25, '--storage', 'sqlite3', '--compress', '--no-progress') == 0
    assert 'wrote' in capsys.readouterr().out
    info = bag_info(out)
    assert info['storage'] == 'sqlite3'
    assert info['topics']['/camera/image_raw/compressed']['count'] == 20
    assert info['duration'] == pytest.approx(38 / 25)
    frames = list(read_bag_frames(out))
    assert [f.position[0] for f in frames] == list(range(20, 60, 2))

    assert _run('play', out, '--info') == 0
    assert json.loads(capsys.readouterr().out)['message_count'] == 40
    assert _run('play', out, '--rate', 0, '--topics', '/ground_truth/pose') == 0
    assert 'published 20 messages' in capsys.readouterr().err


def test_cli_errors(tmp_path, shared_datasets):
    with pytest.raises(SystemExit):
        _parser().parse_args(['convert', 'nordland', 'a', 'b', '--crop', '1,2'])
    with pytest.raises(SystemExit):
        _parser().parse_args(['convert', 'kitti', 'a', 'b'])
    with pytest.raises(FmapVprError, match='--sequence'):
        _run('convert', 'nordland', shared_datasets / 'nordland_tiny', tmp_path / 'x',
             '--no-progress')
    with pytest.raises(FmapVprError, match='does not exist'):
        _run('play', tmp_path / 'missing.mcap')
    with pytest.raises(FmapVprError, match='not a folder'):
        _run('convert', 'gardens-point', tmp_path / 'gp', tmp_path / 'y', '--sequence', 'day')
