"""Tests of the procedural two-condition route (fmap_vpr.synthetic)."""

import csv

import cv2
import numpy as np
import pytest

from fmap_vpr import synthetic as syn

SMALL = (96, 128)


def _thumb(img: np.ndarray) -> np.ndarray:
    """Zero-mean, unit-norm 16x12 grey thumbnail: a crude global image descriptor."""
    g = cv2.resize(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), (16, 12),
                   interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
    g -= g.mean()
    return g / (np.linalg.norm(g) + 1e-9)


def _luma(img: np.ndarray) -> float:
    return float(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean())


def _saturation(img: np.ndarray) -> float:
    return float(cv2.cvtColor(img, cv2.COLOR_RGB2HSV)[..., 1].mean())


@pytest.mark.parametrize('condition', syn.CONDITIONS)
def test_shapes_and_dtype(condition):
    images = syn.render_route(3, condition, size=SMALL)
    assert len(images) == 3
    for img in images:
        assert img.shape == SMALL + (3,)
        assert img.dtype == np.uint8
        assert img.std() > 5  # not a blank frame
    assert syn.render_place(0, 3, condition).shape == syn.DEFAULT_SIZE + (3,)


def test_deterministic_for_a_seed():
    a = syn.render_place(7, 20, 'night', seed=3, size=SMALL, jitter_px=4,
                         along_track_jitter_m=0.5, traverse_seed=11)
    b = syn.render_place(7, 20, 'night', seed=3, size=SMALL, jitter_px=4,
                         along_track_jitter_m=0.5, traverse_seed=11)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, syn.render_place(7, 20, 'night', seed=4, size=SMALL,
                                                  jitter_px=4, along_track_jitter_m=0.5,
                                                  traverse_seed=11))
    # A different traverse of the same place and condition: different noise and jitter.
    assert not np.array_equal(a, syn.render_place(7, 20, 'night', seed=3, size=SMALL,
                                                  jitter_px=4, along_track_jitter_m=0.5,
                                                  traverse_seed=12))
    # render_route is render_place over all indices.
    route = syn.render_route(4, 'winter', seed=2, size=SMALL)
    np.testing.assert_array_equal(route[2], syn.render_place(2, 4, 'winter', seed=2, size=SMALL))


def test_a_place_does_not_depend_on_route_length():
    np.testing.assert_array_equal(syn.render_place(3, 10, 'day', size=SMALL),
                                  syn.render_place(3, 40, 'day', size=SMALL))
    np.testing.assert_array_equal(syn.place_positions(10)[:10], syn.place_positions(40)[:10])


@pytest.mark.slow
def test_neighbouring_places_look_alike_and_distant_ones_differ():
    n, far = 60, 25
    thumbs = np.array([_thumb(img) for img in syn.render_route(n, 'day', size=SMALL)])
    near_sim = np.mean([thumbs[i] @ thumbs[i + 1] for i in range(n - 1)])
    far_sim = np.mean([thumbs[i] @ thumbs[i + far] for i in range(n - far)])
    assert near_sim > far_sim + 0.1
    # A jittered second day traverse: each query is closest to its own place, mostly.
    query = np.array([_thumb(img) for img in syn.render_route(
        n, 'day', size=SMALL, traverse_seed=5, jitter_px=3, along_track_jitter_m=0.5)])
    best = np.argmax(query @ thumbs.T, axis=1)
    assert np.mean(np.abs(best - np.arange(n)) <= 2) > 0.7


def test_conditions_change_appearance_of_the_same_place():
    idx = [0, 15, 30, 45]
    day = [syn.render_place(i, 50, 'day', size=SMALL) for i in idx]
    night = [syn.render_place(i, 50, 'night', size=SMALL) for i in idx]
    winter = [syn.render_place(i, 50, 'winter', size=SMALL) for i in idx]
    for d, n, w in zip(day, night, winter):
        gn = cv2.cvtColor(n, cv2.COLOR_RGB2GRAY)
        gd = cv2.cvtColor(d, cv2.COLOR_RGB2GRAY)
        assert _luma(n) < 0.8 * _luma(d)  # night is darker ...
        assert np.median(gn[:48]) < 0.6 * np.median(gd[:48])  # ... above all off the road
        assert (gn < 40).mean() > 0.2 > 10 * (gd < 40).mean()  # large dark areas
        assert _luma(w) > _luma(d)  # snow is bright
        assert _saturation(w) < 0.7 * _saturation(d)  # winter is washed out
        # Day-time sky (top rows, centre) is blue; the winter sky is grey.
        sky_d = d[:5, 40:88].reshape(-1, 3).mean(0)
        sky_w = w[:5, 40:88].reshape(-1, 3).mean(0)
        assert sky_d[2] > sky_d[0] + 40
        assert abs(sky_w[2] - sky_w[0]) < 20
    # Night images have a heavy-tailed brightness distribution (light sources in the dark).
    n_all = np.concatenate([cv2.cvtColor(n, cv2.COLOR_RGB2GRAY).ravel() for n in night])
    assert np.percentile(n_all, 99.5) > 4 * np.median(n_all)


def test_positions_follow_the_route():
    spacing = 4.0
    pos = syn.place_positions(50, seed=1, place_spacing_m=spacing)
    assert pos.shape == (50, 2)
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    # Chords of a gently curving route: at most the arc length, hardly less.
    assert np.all(steps <= spacing + 1e-6)
    assert np.all(steps > 0.98 * spacing)
    jit = syn.place_positions(50, seed=1, place_spacing_m=spacing, along_track_jitter_m=0.5,
                              traverse_seed=9)
    off = np.linalg.norm(jit - pos, axis=1)
    assert np.all(off <= 0.5 + 1e-6) and off.max() > 0.1


def test_write_demo_dataset(tmp_path):
    n = 8
    info = syn.write_demo_dataset(tmp_path / 'demo', num_places=n, query_condition='winter',
                                  seed=5, size=SMALL)
    for name in ('reference', 'query'):
        folder = tmp_path / 'demo' / name
        pngs = sorted(p.name for p in folder.glob('*.png'))
        assert pngs == [f'{i:06d}.png' for i in range(n)]
        with open(folder / 'positions.csv', newline='') as f:
            rows = list(csv.DictReader(f))
        assert [int(r['index']) for r in rows] == list(range(n))
        xy = np.array([[float(r['x']), float(r['y'])] for r in rows])
        np.testing.assert_allclose(xy, info[f'{name}_positions'], atol=1e-3)
        img = cv2.cvtColor(cv2.imread(str(folder / '000003.png')), cv2.COLOR_BGR2RGB)
        assert img.shape == SMALL + (3,)
    assert info['reference_dir'] == tmp_path / 'demo' / 'reference'
    assert [p.name for p in info['query_images']] == [f'{i:06d}.png' for i in range(n)]
    assert info['query_condition'] == 'winter' and info['num_places'] == n
    # The reference is the plain day traverse, written losslessly.
    ref3 = cv2.cvtColor(cv2.imread(str(info['reference_images'][3])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(ref3, syn.render_place(3, n, 'day', seed=5, size=SMALL,
                                                         traverse_seed=0))
    np.testing.assert_allclose(info['reference_positions'], syn.place_positions(n, seed=5),
                               atol=1e-9)
    # Query i is near reference i: closer than half a place spacing.
    gap = np.linalg.norm(info['query_positions'] - info['reference_positions'], axis=1)
    assert np.all(gap < syn.DEFAULT_SPACING_M / 2)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        syn.render_route(2, 'fog')
    with pytest.raises(ValueError):
        syn.render_route(0)
    with pytest.raises(IndexError):
        syn.render_place(5, 5)
    with pytest.raises(ValueError):
        syn.write_demo_dataset('/nonexistent', query_condition='rain')


@pytest.mark.parametrize('condition, car_s, behind', [('day', 213.0877, 1.23),
                                                       ('night', 346.2735, 1.22)])
def test_a_car_at_the_near_plane_on_a_bend_draws_its_visible_parts(condition, car_s, behind):
    # A car of seed 0 seen from just behind: its body lies beyond the near plane, a wheel
    # (0.75 m off its line, the road bending) before it; the renderer skips that wheel.
    from fmap_vpr.synthetic.camera import Camera
    from fmap_vpr.synthetic.render import LOOKS, Renderer
    from fmap_vpr.synthetic.route import _traverse_id
    from fmap_vpr.synthetic.world import LANE, NEAR, make_cars, make_world

    world = make_world(0, 2000.0)
    cars = make_cars(0, _traverse_id(condition, None), 2000.0)
    car = cars[np.argmin(np.abs(cars['s'] - car_s))]
    cam = Camera(world, float(car['s']) - behind, SMALL, lateral=LANE)
    s, d = float(car['s']), float(car['side']) * float(car['d'])
    depths = [float(cam.ground(s, d + ox)[1]) for ox in (0.0, -0.75, 0.75)]
    assert depths[0] > NEAR and min(depths[1:]) <= NEAR  # the case, not a neighbour
    r = Renderer(world, cars, cam, LOOKS[condition], np.random.default_rng(0))
    assert car in r.visible(cars, 's', 's')  # objects() draws it
    r.car(car)  # raised a TypeError drawing the wheel behind the near plane
