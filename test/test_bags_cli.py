import json

import pytest

from fmap_vpr.bags import bag_info, read_bag_frames
from fmap_vpr.cli import main


def _run(*argv):
    return main([str(a) for a in argv])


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


def test_cli_errors(tmp_path, shared_datasets, capsys):
    with pytest.raises(SystemExit):
        main(['convert', 'nordland', 'a', 'b', '--crop', '1,2'])
    with pytest.raises(SystemExit):
        main(['convert', 'kitti', 'a', 'b'])
    capsys.readouterr()
    for argv, message in (
            (('convert', 'nordland', shared_datasets / 'nordland_tiny', tmp_path / 'x',
              '--no-progress'), '--sequence'),
            (('play', tmp_path / 'missing.mcap'), 'does not exist'),
            (('convert', 'gardens-point', tmp_path / 'gp', tmp_path / 'y', '--sequence',
              'day'), 'not a folder')):
        assert _run(*argv) == 1
        err = capsys.readouterr().err
        assert err.startswith('fmap-vpr: error: ') and message in err, err


def test_build_db_names_the_bags_topics_for_a_wrong_image_topic(shared_datasets, tmp_path,
                                                                capsys):
    """build-db --bag --topic X, X no image topic of the bag: the bag's topics, not 'no image'."""
    bag = tmp_path / 'summer'
    assert _run('convert', 'nordland', shared_datasets / 'nordland_tiny', bag, '--sequence',
                'summer', '--end', 3, '--no-progress') == 0
    capsys.readouterr()
    for topic, message in (
            ('/camera/image_raw/compressed', 'image topic /camera/image_raw/compressed is not '
             'in the bag (topics: /camera/image_raw, /ground_truth/pose)'),
            ('/ground_truth/pose', 'image topic /ground_truth/pose has type '
             'geometry_msgs/msg/PoseStamped')):
        assert _run('build-db', '--bag', bag, '--topic', topic, '--out', tmp_path / 'db.npz',
                    '--quiet') == 1
        err = capsys.readouterr().err
        assert message in err, err
    assert not (tmp_path / 'db.npz').exists()


def test_convert_skips_or_refuses_an_unreadable_image(tmp_path, capsys):
    import cv2
    import numpy as np
    folder = tmp_path / 'imgs'
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f'f{i}.png'), np.full((6, 8, 3), i * 40, np.uint8))
    good = (folder / 'f2.png').read_bytes()
    (folder / 'f2.png').write_bytes(good[:len(good) // 2])  # truncated by a full disk
    assert _run('convert', 'folder', folder, tmp_path / 'bag', '--no-progress') == 1
    err = capsys.readouterr().err
    assert 'frame 2: cannot read image' in err and '--on-bad-image skip' in err
    assert not (tmp_path / 'bag').exists()
    assert _run('convert', 'folder', folder, tmp_path / 'bag', '--no-progress',
                '--on-bad-image', 'skip') == 0
    out, err = capsys.readouterr()
    assert 'wrote' in out and '4 frames' in out
    assert 'warning: skipped frame 2: cannot read image' in err and 'f2.png' in err
    frames = list(read_bag_frames(tmp_path / 'bag'))
    assert [f.source_index for f in frames] == [0, 1, 3, 4]  # the others keep their numbers
    assert [int(f.image[0, 0, 0]) for f in frames] == [0, 40, 120, 160]
