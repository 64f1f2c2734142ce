"""The procedural route: road geometry and the static objects along it (any condition)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

DS = 0.5  # route sampling step (m)
FAR = 140.0  # far clipping distance along the route (m)
NEAR = 1.2  # near clipping distance (m)
BEHIND = 30.0  # objects this far behind the camera are still generated (m)
CAM_H = 1.6  # camera height above the road (m)
ROAD_HALF = 5.0  # road half width (m): two lanes plus a parking strip on each side
WALK = 2.5  # pavement width (m)
LANE = 2.0  # lateral offset of the lane centres from the road centre line (m)

# Facade palette (RGB, 0..1): brick, sandstone, white render, grey concrete, pastel ...
_FACADES = np.array([
    [0.62, 0.30, 0.22], [0.78, 0.68, 0.50], [0.88, 0.86, 0.80], [0.55, 0.55, 0.56],
    [0.45, 0.52, 0.62], [0.80, 0.58, 0.40], [0.50, 0.40, 0.32], [0.70, 0.76, 0.66],
    [0.85, 0.75, 0.60], [0.36, 0.36, 0.40], [0.72, 0.44, 0.40], [0.92, 0.90, 0.72],
], dtype=np.float32)
_ROOFS = np.array([
    [0.42, 0.18, 0.14], [0.25, 0.25, 0.28], [0.35, 0.30, 0.28], [0.48, 0.48, 0.50],
    [0.20, 0.32, 0.30],
], dtype=np.float32)
_SIGNS = np.array([
    [0.85, 0.10, 0.10], [0.10, 0.35, 0.80], [0.10, 0.55, 0.25], [0.95, 0.80, 0.10],
    [0.95, 0.95, 0.95], [0.90, 0.45, 0.05],
], dtype=np.float32)
_CARS = np.array([
    [0.75, 0.05, 0.05], [0.10, 0.15, 0.50], [0.85, 0.85, 0.85], [0.12, 0.12, 0.12],
    [0.55, 0.55, 0.58], [0.20, 0.40, 0.25],
], dtype=np.float32)


@dataclass(frozen=True)
class World:
    """Route geometry and the static objects along it (arrays, one row per object)."""

    xy: np.ndarray  # (N, 2) route centre line sampled every DS metres
    heading: np.ndarray  # (N,) heading (rad) of the route at each sample
    buildings: np.ndarray  # structured array, see _building_dtype
    trees: np.ndarray
    lamps: np.ndarray
    signs: np.ndarray
    fences: np.ndarray
    hills: np.ndarray  # (K, 3) amplitude (rad), frequency, phase of the hill line
    length: float
    sun: int  # side of the road (-1 left, +1 right) the sun shines from


_BUILDING = np.dtype([
    ('s0', 'f4'), ('s1', 'f4'), ('side', 'i1'), ('d', 'f4'), ('h', 'f4'), ('depth', 'f4'),
    ('color', 'f4', 3), ('roof', 'f4', 3), ('pitched', '?'), ('floor_h', 'f4'),
    ('win_w', 'f4'), ('win_fx', 'f4'), ('win_fy', 'f4'), ('shop', '?'), ('shop_color', 'f4', 3),
    ('key', 'u8'),
])
_TREE = np.dtype([('s', 'f4'), ('side', 'i1'), ('d', 'f4'), ('h', 'f4'), ('r', 'f4'),
                  ('color', 'f4', 3), ('conifer', '?')])
_LAMP = np.dtype([('s', 'f4'), ('side', 'i1'), ('d', 'f4'), ('h', 'f4')])
_SIGN = np.dtype([('s', 'f4'), ('side', 'i1'), ('d', 'f4'), ('h', 'f4'), ('w', 'f4'),
                  ('color', 'f4', 3), ('stripes', 'i1')])
_FENCE = np.dtype([('s0', 'f4'), ('s1', 'f4'), ('side', 'i1'), ('d', 'f4'), ('h', 'f4'),
                   ('color', 'f4', 3)])
_CAR = np.dtype([('s', 'f4'), ('side', 'i1'), ('d', 'f4'), ('color', 'f4', 3)])


def _smooth_noise(rng: np.random.Generator, s: np.ndarray,
                  scales: tuple[float, ...]) -> np.ndarray:
    """Sum of random-phase sinusoids of the given wavelengths (m), roughly in [-1, 1]."""
    out = np.zeros_like(s, dtype=np.float64)
    for lam in scales:
        out += np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
    return out / max(len(scales), 1)


def _generate_side(rng: np.random.Generator, length: float, side: int,
                   district: Callable[[float], float]) -> dict[str, Any]:
    """Generate the lots along one side of the road, sequentially from s = -BEHIND."""
    buildings, trees, lamps, signs, fences = [], [], [], [], []
    s = -BEHIND
    lamp_s = rng.uniform(0, 30) - BEHIND
    while s < length:
        dens = float(district(s))  # 0 = park / fields, 1 = dense town
        lot = rng.uniform(7.0, 16.0) if dens > 0.45 else rng.uniform(10.0, 26.0)
        kind = rng.random()
        if kind < 0.2 + 0.7 * dens:  # building
            floors = int(np.clip(rng.normal(1.5 + 5.0 * dens ** 1.5, 1.2), 1, 10))
            floor_h = rng.uniform(2.8, 3.6)
            pitched = bool(rng.random() < 0.75 - 0.6 * dens)
            b = np.zeros((), dtype=_BUILDING)
            gap = rng.uniform(0.0, 1.5) if dens > 0.5 else rng.uniform(1.0, 5.0)
            b['s0'], b['s1'] = s + gap / 2, s + lot - gap / 2
            b['side'] = side
            b['d'] = ROAD_HALF + WALK + (rng.uniform(0.5, 3.0) if dens > 0.5
                                           else rng.uniform(2.0, 10.0))
            b['h'] = floors * floor_h + rng.uniform(0.3, 1.2)
            b['depth'] = rng.uniform(6.0, 14.0)
            c = _FACADES[rng.integers(len(_FACADES))] * rng.uniform(0.85, 1.1)
            b['color'] = np.clip(c + rng.normal(0, 0.03, 3), 0, 1)
            b['roof'] = _ROOFS[rng.integers(len(_ROOFS))]
            b['pitched'] = pitched
            b['floor_h'] = floor_h
            b['win_w'] = rng.uniform(2.0, 3.8)
            b['win_fx'] = rng.uniform(0.35, 0.7)
            b['win_fy'] = rng.uniform(0.35, 0.6)
            b['shop'] = bool(rng.random() < 0.8 * dens)
            b['shop_color'] = _SIGNS[rng.integers(len(_SIGNS))]
            b['key'] = rng.integers(0, 2 ** 63)
            buildings.append(b)
            if rng.random() < 0.5 - 0.3 * dens:  # front garden fence
                f = np.zeros((), dtype=_FENCE)
                f['s0'], f['s1'], f['side'] = s, s + lot, side
                f['d'] = ROAD_HALF + WALK + 0.3
                f['h'] = rng.uniform(0.6, 1.4)
                f['color'] = rng.choice([[0.9, 0.9, 0.88], [0.45, 0.32, 0.2], [0.3, 0.3, 0.3],
                                         [0.6, 0.25, 0.2]])
                fences.append(f)
        else:  # trees, sometimes a field with nothing but a fence
            n = int(rng.integers(0, 4)) if rng.random() < 0.85 else 0
            for _ in range(n):
                t = np.zeros((), dtype=_TREE)
                t['s'] = s + rng.uniform(0, lot)
                t['side'] = side
                t['d'] = ROAD_HALF + WALK + rng.uniform(0.5, 12.0)
                t['h'] = rng.uniform(4.0, 13.0)
                t['r'] = t['h'] * rng.uniform(0.2, 0.4)
                t['color'] = np.clip([0.20, 0.42, 0.15] + rng.normal(0, 0.06, 3), 0, 1)
                t['conifer'] = bool(rng.random() < 0.3)
                trees.append(t)
            if n == 0 or rng.random() < 0.3:
                f = np.zeros((), dtype=_FENCE)
                f['s0'], f['s1'], f['side'] = s, s + lot, side
                f['d'] = ROAD_HALF + WALK + rng.uniform(0.3, 1.0)
                f['h'] = rng.uniform(0.8, 1.8)
                f['color'] = rng.choice([[0.55, 0.42, 0.28], [0.6, 0.6, 0.58], [0.3, 0.32, 0.3]])
                fences.append(f)
        if rng.random() < 0.12:  # road sign at the kerb
            g = np.zeros((), dtype=_SIGN)
            g['s'], g['side'] = s + rng.uniform(0, lot), side
            g['d'] = ROAD_HALF + 0.6
            g['h'] = rng.uniform(1.8, 3.0)
            g['w'] = rng.uniform(0.6, 1.6)
            g['color'] = _SIGNS[rng.integers(len(_SIGNS))]
            g['stripes'] = rng.integers(0, 4)
            signs.append(g)
        while lamp_s < s + lot:
            lamp = np.zeros((), dtype=_LAMP)
            lamp['s'], lamp['side'] = lamp_s, side
            lamp['d'] = ROAD_HALF + 0.5
            lamp['h'] = rng.uniform(5.5, 7.5)
            lamps.append(lamp)
            lamp_s += rng.uniform(22.0, 40.0) * (1.6 - 0.8 * dens)
        s += lot
    return {'buildings': buildings, 'trees': trees, 'lamps': lamps, 'signs': signs,
            'fences': fences}


@functools.lru_cache(maxsize=8)
def make_world(seed: int, length: float) -> World:
    """Generate the route and its static objects. A prefix does not depend on ``length``."""
    root = np.random.SeedSequence([int(seed), 0x5EED])
    r_route, r_left, r_right, r_hills, r_dist = (np.random.default_rng(c)
                                                 for c in root.spawn(5))
    n = int(np.ceil((length + FAR + 2 * BEHIND) / DS)) + 2
    s = -BEHIND + DS * np.arange(n)
    # Curvature: slow bends (|kappa| <= ~1/70 m) plus occasional sharper turns.
    kappa = 0.010 * _smooth_noise(r_route, s, (900.0, 410.0, 230.0))
    kappa += 0.012 * np.clip(2.5 * _smooth_noise(r_route, s, (170.0, 121.0)) - 1.2, 0, None)
    heading = np.cumsum(kappa) * DS
    heading -= heading[int(round(BEHIND / DS))]
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0) * DS
    xy -= xy[int(round(BEHIND / DS))]
    dist_phase = _smooth_noise(r_dist, s, (520.0, 260.0, 140.0))

    def district(x: float) -> float:
        return float(np.clip(0.5 + 0.9 * np.interp(x, s, dist_phase), 0.0, 1.0))

    objs: dict[str, list[tuple[Any, ...]]] = {
        k: [] for k in ('buildings', 'trees', 'lamps', 'signs', 'fences')}
    for rng, side in ((r_left, -1), (r_right, 1)):
        part = _generate_side(rng, length + FAR, side, district)
        for k in objs:
            objs[k].extend(part[k])
    dtypes = {'buildings': _BUILDING, 'trees': _TREE, 'lamps': _LAMP, 'signs': _SIGN,
              'fences': _FENCE}
    arrays = {k: np.array(v, dtype=dtypes[k]) if v else np.zeros(0, dtype=dtypes[k])
              for k, v in objs.items()}
    octave = np.arange(1, 9)
    hills = np.stack([r_hills.uniform(0.004, 0.02, 8) / np.sqrt(octave), octave,
                      r_hills.uniform(0, 2 * np.pi, 8)], axis=1)
    return World(xy=xy, heading=heading, hills=hills, length=float(length),
                  sun=1 if r_hills.random() < 0.5 else -1, **arrays)


@functools.lru_cache(maxsize=8)
def make_cars(seed: int, traverse: int, length: float) -> np.ndarray:
    """Parked cars: transient objects that differ between traverses."""
    rng = np.random.default_rng([int(seed), int(traverse), 0xCA5])
    cars = []
    s = -BEHIND + rng.exponential(25.0)
    while s < length + FAR:
        c = np.zeros((), dtype=_CAR)
        c['s'], c['side'] = s, rng.choice([-1, 1])
        c['d'] = ROAD_HALF - 1.0
        c['color'] = _CARS[rng.integers(len(_CARS))]
        cars.append(c)
        s += rng.exponential(25.0) + 5.0
    return np.array(cars, dtype=_CAR)
