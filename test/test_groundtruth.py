import numpy as np
import pytest
import scipy.io

from fmap_vpr.errors import FmapVprError
from fmap_vpr.geo import latlon_to_local
from fmap_vpr.groundtruth import GroundTruth
from fmap_vpr.triplets import draw_negatives, nearest_references, references_from_ground_truth


def test_frame_tolerance():
    gt = GroundTruth.from_frames(4, 6, 1)
    assert gt.true_references(0).tolist() == [0, 1]
    assert gt.true_references(3).tolist() == [2, 3, 4]
    gt = GroundTruth.from_frames(2, 10, 2, query_frames=[5, 9], reference_frames=np.arange(10))
    assert gt.true_references(1).tolist() == [7, 8, 9]


def test_position_tolerance_hand_computed():
    ref = np.array([[0, 0], [10, 0], [20, 0], [30, 0]], float)
    q = np.array([[14, 0], [100, 100]], float)
    gt = GroundTruth.from_positions(q, ref, 6.0)
    assert gt.true_references(0).tolist() == [1, 2]
    assert gt.has_match().tolist() == [True, False]


def test_corridor_csv(shared_datasets):
    path = shared_datasets / 'corridor' / 'ground_truth.csv'
    gt = GroundTruth.from_file(path, 111, 111)
    lines = path.read_text().strip().splitlines()[1:]
    q, refs = lines[10].split(',', 1)
    assert gt.true_references(int(q)).tolist() == sorted(int(r) for r in refs.split())


def test_npy_npz_mat_round_trip(tmp_path):
    m = np.random.default_rng(0).random((5, 7)) < 0.3
    np.save(tmp_path / 'gt.npy', m)
    np.savez(tmp_path / 'gt.npz', gt=m)
    scipy.io.savemat(tmp_path / 'gt.mat', {'GT': m.T.astype(np.uint8), 'other': np.ones(3)})
    for name in ('gt.npy', 'gt.npz', 'gt.mat'):
        gt = GroundTruth.from_file(tmp_path / name, 5, 7)  # .mat stored transposed
        np.testing.assert_array_equal(gt.matrix, m)
    scipy.io.savemat(tmp_path / 'two.mat', {'A': m, 'B': m})
    with pytest.raises(FmapVprError, match='choose the matrix'):
        GroundTruth.from_file(tmp_path / 'two.mat')
    np.testing.assert_array_equal(GroundTruth.from_file(f'{tmp_path}/two.mat:B').matrix, m)
    with pytest.raises(FmapVprError, match='expected'):
        GroundTruth.from_file(tmp_path / 'gt.npy', 4, 4)
    with pytest.raises(FmapVprError, match='does not exist'):
        GroundTruth.from_file(tmp_path / 'missing.csv')


def test_bad_csv(tmp_path):
    (tmp_path / 'bad.csv').write_text('query_index,reference_indices\n0,1 2\nx,3\n')
    with pytest.raises(FmapVprError, match='bad query index'):
        GroundTruth.from_file(tmp_path / 'bad.csv')


def test_triplet_selection():
    ref = np.array([[0, 0], [5, 0], [10, 0]], float)
    assert nearest_references(np.array([[6, 1], [-3, 0]]), ref).tolist() == [1, 0]
    gt = np.zeros((2, 5), bool)
    gt[0, [1, 2, 3]] = True
    gt[1, 4] = True
    assert references_from_ground_truth(gt, [0, 1]).tolist() == [2, 4]
    neg = draw_negatives(np.array([10, 50, 90]), 100, exclusion=20, seed=3, num_negatives=40)
    assert neg.shape == (3, 40)
    assert np.all(np.abs(neg - np.array([10, 50, 90])[:, None]) > 20)
    again = draw_negatives(np.array([10, 50, 90]), 100, exclusion=20, seed=3, num_negatives=40)
    np.testing.assert_array_equal(neg, again)
    with pytest.raises(FmapVprError, match='too small'):
        draw_negatives(np.array([2]), 5, exclusion=10)


def test_latlon_to_local_distances():
    # WGS84 at 27.5 deg S (textbook meridian / parallel arc lengths): one degree of latitude
    # is 110.811 km, one degree of longitude 98.812 km.
    p = latlon_to_local([-27.5, -27.501, -27.5], [153.0, 153.0, 153.001])
    assert np.linalg.norm(p[1] - p[0]) == pytest.approx(110.811, rel=2e-5)
    assert np.linalg.norm(p[2] - p[0]) == pytest.approx(98.812, rel=2e-5)
