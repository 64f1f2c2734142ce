"""Procedural two-condition route: the embedded default dataset of the quick-start demo.

A deterministic "drive" along a continuous, gently curving road is generated from a seed:
lots of buildings (facades with window grids, pitched or flat roofs, shop signs), trees,
street lamps, road signs, fences, lane markings and a distant hill line. Every object has
a fixed position along the route, so neighbouring places see nearly the same scene and
distant places differ, as on a real drive. Each place is rendered by projecting this world
through a pinhole camera under one of three conditions:

``day``
    The reference: blue sky, sunlit and shaded faces, cast shadows on the ground.
``night``
    Dark ambient light, street-lamp light pools and glow, a headlight cone, lit windows
    that do not exist by day, retro-reflecting signs, oncoming headlights, sensor noise.
``winter``
    Snow on verges, pavements, roofs and the road edges, bare trees, grey overcast sky,
    distance haze and low saturation.

Transient objects (parked cars) depend on the traverse, not on the place. A query traverse
is rendered with a different noise seed, a small along-track position offset and small
image-space viewpoint jitter (shift, rotation, scale). Image ``i`` of every traverse shows
place ``i``: the ground truth is exact. Only numpy and OpenCV are used.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ['CONDITIONS', 'DEFAULT_SIZE', 'DEFAULT_SPACING_M', 'place_positions', 'render_place',
           'render_route', 'write_demo_dataset']

CONDITIONS = ('day', 'night', 'winter')
DEFAULT_SIZE = (240, 320)
DEFAULT_SPACING_M = 4.0

_DS = 0.5  # route sampling step (m)
_FAR = 140.0  # far clipping distance along the route (m)
_NEAR = 1.2  # near clipping distance (m)
_BEHIND = 30.0  # objects this far behind the camera are still generated (m)
_CAM_H = 1.6  # camera height above the road (m)
_ROAD_HALF = 5.0  # road half width (m): two lanes plus a parking strip on each side
_WALK = 2.5  # pavement width (m)
_LANE = 2.0  # lateral offset of the lane centres from the road centre line (m)
_SHIFT = 4  # fixed-point bits for cv2 polygon drawing
_SCALE = float(1 << _SHIFT)
_CONDITION_TRAVERSE = {'day': 0, 'night': 1, 'winter': 2}
_NIGHT_AMBIENT = 0.10  # ambient light level at night (1 = daylight)
_NIGHT_NOISE = 0.04  # night sensor noise (std. dev. at full signal, 0..1 units)
_NIGHT_GLOW = 0.5  # gain of the blurred glow around light sources
_NIGHT_EMIT = 0.8  # gain of the light sources themselves
_NIGHT_CONE = 0.6  # gain of the ego headlight cone
_NIGHT_GAMMA = 0.9  # display gamma applied to the night image
_LIT_PERCENT = 45  # percentage of windows lit at night
_LAMP_SPILL = 0.35  # street-lamp light on objects within _LAMP_SPILL_M of the lamp head
_LAMP_SPILL_M = 4.0
_LAMP_POOL = 0.6  # light level of the pool of light on the ground below a lamp
_NIGHT_TINT = np.array([0.85, 0.9, 1.1], np.float32)  # colour of the ambient night light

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


# --------------------------------------------------------------------------------------
# World generation (condition independent)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _World:
    """Route geometry and the static objects along it (arrays, one row per object)."""

    xy: np.ndarray  # (N, 2) route centre line sampled every _DS metres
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


def _generate_side(rng: np.random.Generator, length: float, side: int, district) -> dict:
    """Generate the lots along one side of the road, sequentially from s = -_BEHIND."""
    buildings, trees, lamps, signs, fences = [], [], [], [], []
    s = -_BEHIND
    lamp_s = rng.uniform(0, 30) - _BEHIND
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
            b['d'] = _ROAD_HALF + _WALK + (rng.uniform(0.5, 3.0) if dens > 0.5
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
                f['d'] = _ROAD_HALF + _WALK + 0.3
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
                t['d'] = _ROAD_HALF + _WALK + rng.uniform(0.5, 12.0)
                t['h'] = rng.uniform(4.0, 13.0)
                t['r'] = t['h'] * rng.uniform(0.2, 0.4)
                t['color'] = np.clip([0.20, 0.42, 0.15] + rng.normal(0, 0.06, 3), 0, 1)
                t['conifer'] = bool(rng.random() < 0.3)
                trees.append(t)
            if n == 0 or rng.random() < 0.3:
                f = np.zeros((), dtype=_FENCE)
                f['s0'], f['s1'], f['side'] = s, s + lot, side
                f['d'] = _ROAD_HALF + _WALK + rng.uniform(0.3, 1.0)
                f['h'] = rng.uniform(0.8, 1.8)
                f['color'] = rng.choice([[0.55, 0.42, 0.28], [0.6, 0.6, 0.58], [0.3, 0.32, 0.3]])
                fences.append(f)
        if rng.random() < 0.12:  # road sign at the kerb
            g = np.zeros((), dtype=_SIGN)
            g['s'], g['side'] = s + rng.uniform(0, lot), side
            g['d'] = _ROAD_HALF + 0.6
            g['h'] = rng.uniform(1.8, 3.0)
            g['w'] = rng.uniform(0.6, 1.6)
            g['color'] = _SIGNS[rng.integers(len(_SIGNS))]
            g['stripes'] = rng.integers(0, 4)
            signs.append(g)
        while lamp_s < s + lot:
            lamp = np.zeros((), dtype=_LAMP)
            lamp['s'], lamp['side'] = lamp_s, side
            lamp['d'] = _ROAD_HALF + 0.5
            lamp['h'] = rng.uniform(5.5, 7.5)
            lamps.append(lamp)
            lamp_s += rng.uniform(22.0, 40.0) * (1.6 - 0.8 * dens)
        s += lot
    return {'buildings': buildings, 'trees': trees, 'lamps': lamps, 'signs': signs,
            'fences': fences}


@functools.lru_cache(maxsize=8)
def _make_world(seed: int, length: float) -> _World:
    """Generate the route and its static objects. A prefix does not depend on ``length``."""
    root = np.random.SeedSequence([int(seed), 0x5EED])
    r_route, r_left, r_right, r_hills, r_dist = (np.random.default_rng(c)
                                                 for c in root.spawn(5))
    n = int(np.ceil((length + _FAR + 2 * _BEHIND) / _DS)) + 2
    s = -_BEHIND + _DS * np.arange(n)
    # Curvature: slow bends (|kappa| <= ~1/70 m) plus occasional sharper turns.
    kappa = 0.010 * _smooth_noise(r_route, s, (900.0, 410.0, 230.0))
    kappa += 0.012 * np.clip(2.5 * _smooth_noise(r_route, s, (170.0, 121.0)) - 1.2, 0, None)
    heading = np.cumsum(kappa) * _DS
    heading -= heading[int(round(_BEHIND / _DS))]
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0) * _DS
    xy -= xy[int(round(_BEHIND / _DS))]
    dist_phase = _smooth_noise(r_dist, s, (520.0, 260.0, 140.0))

    def district(x: float) -> float:
        return float(np.clip(0.5 + 0.9 * np.interp(x, s, dist_phase), 0.0, 1.0))

    objs = {k: [] for k in ('buildings', 'trees', 'lamps', 'signs', 'fences')}
    for rng, side in ((r_left, -1), (r_right, 1)):
        part = _generate_side(rng, length + _FAR, side, district)
        for k in objs:
            objs[k].extend(part[k])
    dtypes = {'buildings': _BUILDING, 'trees': _TREE, 'lamps': _LAMP, 'signs': _SIGN,
              'fences': _FENCE}
    arrays = {k: np.array(v, dtype=dtypes[k]) if v else np.zeros(0, dtype=dtypes[k])
              for k, v in objs.items()}
    k = np.arange(1, 9)
    hills = np.stack([r_hills.uniform(0.004, 0.02, 8) / np.sqrt(k), k,
                      r_hills.uniform(0, 2 * np.pi, 8)], axis=1)
    return _World(xy=xy, heading=heading, hills=hills, length=float(length),
                  sun=1 if r_hills.random() < 0.5 else -1, **arrays)


@functools.lru_cache(maxsize=8)
def _make_cars(seed: int, traverse: int, length: float) -> np.ndarray:
    """Parked cars: transient objects that differ between traverses."""
    rng = np.random.default_rng([int(seed), int(traverse), 0xCA5])
    cars = []
    s = -_BEHIND + rng.exponential(25.0)
    while s < length + _FAR:
        c = np.zeros((), dtype=_CAR)
        c['s'], c['side'] = s, rng.choice([-1, 1])
        c['d'] = _ROAD_HALF - 1.0
        c['color'] = _CARS[rng.integers(len(_CARS))]
        cars.append(c)
        s += rng.exponential(25.0) + 5.0
    return np.array(cars, dtype=_CAR)


# --------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------


class _Camera:
    """Pinhole camera at route position ``s`` looking along the route."""

    def __init__(self, world: _World, s: float, size: tuple[int, int], lateral: float = 0.0):
        self.h, self.w = size
        self.f = 0.85 * self.w  # ~61 degree horizontal field of view
        self.cx = self.w / 2.0
        self.cy = 0.46 * self.h
        self.world = world
        self.s = s
        i = (s + _BEHIND) / _DS
        base = np.arange(len(world.heading))
        self.heading = float(np.interp(i, base, world.heading))
        fwd = np.array([np.cos(self.heading), np.sin(self.heading)])
        self.fwd, self.right = fwd, np.array([-fwd[1], fwd[0]])
        pos = np.array([np.interp(i, base, world.xy[:, 0]), np.interp(i, base, world.xy[:, 1])])
        self.pos = pos + lateral * self.right
        self._base = base

    def ground(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame (x right, z forward) of route points ``s`` offset laterally by ``d``."""
        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        i = (s + _BEHIND) / _DS
        hd = np.interp(i, self._base, self.world.heading)
        px = np.interp(i, self._base, self.world.xy[:, 0]) - np.sin(hd) * d
        py = np.interp(i, self._base, self.world.xy[:, 1]) + np.cos(hd) * d
        rx, ry = px - self.pos[0], py - self.pos[1]
        return rx * self.right[0] + ry * self.right[1], rx * self.fwd[0] + ry * self.fwd[1]

    def project(self, s, d, height) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (u, v) and depth z of world points; z <= _NEAR marks invisible points."""
        x, z = self.ground(s, d)
        zc = np.maximum(z, 1e-3)
        u = self.cx + self.f * x / zc
        v = self.cy - self.f * (np.asarray(height, dtype=np.float64) - _CAM_H) / zc
        return np.stack([u, v], axis=-1), z


def _poly(img: np.ndarray, pts: np.ndarray, color) -> None:
    """Fill one polygon (or a (K, P, 2) batch) with anti-aliasing and sub-pixel precision."""
    pts = np.asarray(pts)
    if pts.ndim == 2:
        pts = pts[None]
    if len(pts) == 0:
        return
    p = np.clip(pts * _SCALE, -1e6, 1e6).astype(np.int32)
    cv2.fillPoly(img, list(p), _col(color), lineType=cv2.LINE_AA, shift=_SHIFT)


def _col(color) -> tuple[float, ...]:
    c = np.clip(np.asarray(color, dtype=np.float64) * 255.0, 0, 255)
    return tuple(float(x) for x in c)


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Look:
    """Condition-dependent palette and lighting parameters."""

    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    hills: tuple[float, float, float]
    verge: tuple[float, float, float]
    walk: tuple[float, float, float]
    road: tuple[float, float, float]
    marking: tuple[float, float, float]
    fog: tuple[float, float, float]
    fog_dist: float
    shade: float  # brightness of faces turned away from the sun
    shadows: bool
    snow: bool
    night: bool


_LOOKS = {
    'day': _Look(sky_top=(0.25, 0.50, 0.90), sky_horizon=(0.70, 0.82, 0.95),
                 hills=(0.45, 0.55, 0.55), verge=(0.33, 0.50, 0.20), walk=(0.68, 0.66, 0.62),
                 road=(0.36, 0.36, 0.38), marking=(0.95, 0.95, 0.92), fog=(0.72, 0.80, 0.90),
                 fog_dist=600.0, shade=0.62, shadows=True, snow=False, night=False),
    'night': _Look(sky_top=(0.03, 0.04, 0.09), sky_horizon=(0.22, 0.17, 0.18),
                   hills=(0.10, 0.10, 0.14), verge=(0.33, 0.50, 0.20), walk=(0.68, 0.66, 0.62),
                   road=(0.36, 0.36, 0.38), marking=(0.95, 0.95, 0.92), fog=(0.0, 0.0, 0.0),
                   fog_dist=120.0, shade=0.9, shadows=False, snow=False, night=True),
    'winter': _Look(sky_top=(0.66, 0.68, 0.70), sky_horizon=(0.82, 0.83, 0.84),
                    hills=(0.78, 0.79, 0.82), verge=(0.93, 0.94, 0.96), walk=(0.88, 0.89, 0.91),
                    road=(0.74, 0.74, 0.76), marking=(0.80, 0.80, 0.80),
                    fog=(0.80, 0.81, 0.83), fog_dist=110.0, shade=0.85, shadows=False,
                    snow=True, night=False),
}


class _Renderer:
    """Draws one frame: albedo (reflectance under the condition's light) + emissive light."""

    def __init__(self, world: _World, cars: np.ndarray, cam: _Camera, look: _Look,
                 rng: np.random.Generator):
        self.world, self.cars, self.cam, self.look, self.rng = world, cars, cam, look, rng
        h, w = cam.h, cam.w
        self.img = np.zeros((h, w, 3), np.uint8)
        self.emit = np.zeros((h, w, 3), np.uint8) if look.night else None
        self.light = np.zeros((h, w), np.float32) if look.night else None
        self.sun = float(world.sun)

    # -- helpers ------------------------------------------------------------------------

    def fogged(self, color, z) -> np.ndarray:
        a = float(np.exp(-max(float(z), 0.0) / self.look.fog_dist))
        return a * np.asarray(color, np.float32) + (1 - a) * np.asarray(self.look.fog, np.float32)

    def quad(self, s0, s1, d0, d1, h0, h1):
        """Project the quad (s0, d0, h0) (s1, d1, h0) (s1, d1, h1) (s0, d0, h1)."""
        s = np.array([s0, s1, s1, s0])
        d = np.array([d0, d1, d1, d0])
        hh = np.array([h0, h0, h1, h1])
        return self.cam.project(s, d, hh)

    # -- background ---------------------------------------------------------------------

    def sky_and_ground(self) -> None:
        h, w, cy = self.cam.h, self.cam.w, self.cam.cy
        lk = self.look
        rows = np.arange(h, dtype=np.float32)[:, None]
        t = np.clip(rows / max(cy, 1), 0, 1) ** 1.5
        sky = (1 - t) * np.array(lk.sky_top, np.float32) + t * np.array(lk.sky_horizon, np.float32)
        self.img[:] = (np.broadcast_to(sky[:, None, :], (h, w, 3)) * 255).astype(np.uint8)
        self.sky = self.img.copy()  # pixels still equal to this at the end show the sky
        if lk.night:  # a few stars
            n = 25
            ys = self.rng.integers(0, max(int(cy) - 10, 1), n)
            xs = self.rng.integers(0, w, n)
            self.emit[ys, xs] = 90
        # Hill line: height as a function of the world bearing of each column.
        cols = np.arange(w, dtype=np.float64)
        bearing = self.cam.heading + np.arctan((cols - self.cam.cx) / self.cam.f)
        px, py = self.cam.pos / 3000.0
        hills = np.zeros(w)
        for amp, k, ph in self.world.hills:
            hills += amp * (1.2 + np.sin(k * bearing + ph + 3 * px - 2 * py))
        top = cy - self.cam.f * np.tan(hills)
        pts = np.concatenate([np.stack([cols, top], 1), [[w, cy + 2], [0, cy + 2]]])
        _poly(self.img, pts, lk.hills)
        _poly(self.img, np.array([[0, cy], [w, cy], [w, h], [0, h]]), lk.verge)

    def road(self) -> None:
        cam, lk = self.cam, self.look
        s = cam.s + np.concatenate([np.linspace(_NEAR, 12, 12), np.geomspace(12.5, _FAR, 24)])

        def strip(d0, d1, color, ss=s):
            a, _ = cam.project(ss, np.full_like(ss, d0), 0.0)
            b, _ = cam.project(ss, np.full_like(ss, d1), 0.0)
            _poly(self.img, np.concatenate([a, b[::-1]]), color)

        for side in (-1, 1):
            strip(side * _ROAD_HALF, side * (_ROAD_HALF + _WALK), lk.walk)
            strip(side * _ROAD_HALF, side * (_ROAD_HALF + 0.25), np.array(lk.walk) * 0.8)
        strip(-_ROAD_HALF, _ROAD_HALF, lk.road)
        if lk.snow:  # snow banks on the road edges, dark wet tyre tracks in each lane
            for side in (-1, 1):
                strip(side * (_ROAD_HALF - 0.8), side * _ROAD_HALF, lk.walk)
                for track in (_LANE - 0.8, _LANE + 0.8):
                    strip(side * (track - 0.25), side * (track + 0.25), (0.48, 0.48, 0.50))
        # Lane markings: centre dashes every 9 m, edge lines; snow hides most of them.
        first = np.floor((cam.s + _NEAR) / 9.0) * 9.0
        dashes = []
        for s0 in np.arange(first, cam.s + 70.0, 9.0):
            a0, a1 = max(s0, cam.s + _NEAR), s0 + 3.0
            if a1 <= a0:
                continue
            uv, _ = self.quad(a0, a1, -0.08, -0.08, 0, 0)
            uv2, _ = self.quad(a0, a1, 0.08, 0.08, 0, 0)
            dashes.append(np.concatenate([uv[:2], uv2[1::-1]]))
        if not lk.snow:
            if dashes:
                _poly(self.img, np.array(dashes), lk.marking)
            for side in (-1, 1):
                strip(side * (_LANE + 1.05), side * (_LANE + 1.2), lk.marking)
        if self.look.shadows:
            self.ground_shadows()

    def ground_shadows(self) -> None:
        """Darken the ground where buildings and trees cast shadows (sun from one side)."""
        cam = self.cam
        mask = np.zeros((cam.h, cam.w), np.uint8)
        b = self.visible(self.world.buildings, 's0', 's1')
        lean = 0.55  # shadow length per metre of height, across the road
        for row in b[b['side'] == self.sun]:
            s0, s1 = max(row['s0'], cam.s + _NEAR), row['s1']
            d = float(row['side']) * row['d']
            reach = d - float(row['side']) * min(row['h'] * lean, row['d'] + _ROAD_HALF)
            uv, _ = self.quad(s0, s1, d, d, 0, 0)
            uv2, _ = self.quad(s0 + 2.0, s1 + 2.0, reach, reach, 0, 0)
            _poly(mask, np.concatenate([uv[:2], uv2[1::-1]]), (1.0,))
        t = self.visible(self.world.trees, 's', 's')
        for row in t:
            d = float(row['side']) * (row['d'] - 0.5 * row['h'] * lean * self.sun * row['side'])
            x, z = cam.ground(row['s'] + 1.0, d)
            if z <= _NEAR:
                continue
            u, v = cam.cx + cam.f * x / z, cam.cy + cam.f * _CAM_H / z
            rx, ry = cam.f * row['r'] * 1.2 / z, cam.f * _CAM_H / z * row['r'] / z * 1.2
            cv2.ellipse(mask, ((float(u), float(v)), (float(2 * rx), float(max(2 * ry, 1))), 0),
                        (1,), -1, cv2.LINE_AA)
        sel = mask > 0
        self.img[sel] = (self.img[sel] * 0.55).astype(np.uint8)

    # -- objects ------------------------------------------------------------------------

    def visible(self, arr: np.ndarray, k0: str, k1: str) -> np.ndarray:
        s = self.cam.s
        return arr[(arr[k1] > s + _NEAR) & (arr[k0] < s + _FAR)]

    def objects(self) -> None:
        """Draw all objects far to near (painter's algorithm)."""
        items = []
        for row in self.visible(self.world.buildings, 's0', 's1'):
            items.append((max(row['s0'], self.cam.s + _NEAR), 0, row))
        for row in self.visible(self.world.fences, 's0', 's1'):
            items.append((max(row['s0'], self.cam.s + _NEAR) - 0.01, 1, row))
        for row in self.visible(self.world.trees, 's', 's'):
            items.append((row['s'], 2, row))
        for row in self.visible(self.world.lamps, 's', 's'):
            items.append((row['s'] - 0.02, 3, row))
        for row in self.visible(self.world.signs, 's', 's'):
            items.append((row['s'] - 0.03, 4, row))
        for row in self.visible(self.cars, 's', 's'):
            items.append((row['s'] - 0.04, 5, row))
        draw = (self.building, self.fence, self.tree, self.lamp, self.sign, self.car)
        # Sort by distance along the route, and on a side by lateral offset (far first).
        items.sort(key=lambda it: (-it[0], -float(it[2]['d'])))
        for _, kind, row in items:
            draw[kind](row)

    def building(self, b) -> None:
        cam, lk = self.cam, self.look
        side = float(b['side'])
        s0c = max(float(b['s0']), cam.s + _NEAR)
        s1 = float(b['s1'])
        d0 = side * float(b['d'])
        d1 = side * (float(b['d']) + float(b['depth']))
        h = float(b['h'])
        _, zc = cam.ground(0.5 * (s0c + s1), d0)
        facade_lit = lk.shade if side == self.sun else 1.0
        end_lit = lk.shade * 0.9
        color = np.asarray(b['color'])
        roof = np.asarray(b['roof'])
        if lk.snow:
            color = color * 0.85 + 0.05
        # End wall facing the camera (only if not clipped).
        if b['s0'] > cam.s + _NEAR:
            uv, _ = self.quad(b['s0'], b['s0'], d0, d1, 0, h)
            _poly(self.img, uv, self.fogged(color * end_lit, zc))
            if b['pitched']:
                ridge = h + 0.45 * float(b['depth'])
                uvr, _ = cam.project([b['s0']] * 3, [d0, 0.5 * (d0 + d1), d1], [h, ridge, h])
                _poly(self.img, uvr, self.fogged(color * end_lit, zc))
        uv, _ = self.quad(s0c, s1, d0, d0, 0, h)
        _poly(self.img, uv, self.fogged(color * facade_lit, zc))
        # Roof: pitched roof plane (ridge half way back) or flat roof edge.
        roof_col = np.array(lk.walk) if lk.snow else roof
        if b['pitched']:
            ridge = h + 0.45 * float(b['depth'])
            uvr, _ = self.quad(s0c, s1, d0, 0.5 * (d0 + d1), h, ridge)
            _poly(self.img, uvr, self.fogged(roof_col * (0.95 if lk.snow else 0.8), zc))
        else:
            uvr, _ = self.quad(s0c, s1, d0, d0, h - 0.5, h)
            _poly(self.img, uvr, self.fogged(roof_col if lk.snow else color * 0.6, zc))
        self.windows(b, s0c, d0, zc, facade_lit)

    def windows(self, b, s0c: float, d0: float, zc: float, lit: float) -> None:
        cam, lk = self.cam, self.look
        s0, s1, h = float(b['s0']), float(b['s1']), float(b['h'])
        floors = int(h // float(b['floor_h']))
        ncol = max(int((s1 - s0) // float(b['win_w'])), 1)
        cw = (s1 - s0) / ncol
        fh = float(b['floor_h'])
        j, i = np.meshgrid(np.arange(ncol), np.arange(floors))
        j, i = j.ravel(), i.ravel()
        if b['shop']:  # ground floor is a shop front with a sign band
            keep = i > 0
            j, i = j[keep], i[keep]
            a0, a1 = max(s0 + 0.5, s0c), s1 - 0.5
            if a1 > a0:
                uv, _ = self.quad(a0, a1, d0, d0, 0.3, fh * 0.7)
                glass = (0.15, 0.18, 0.22) if not lk.night else (0.05, 0.05, 0.06)
                _poly(self.img, uv, self.fogged(np.array(glass), zc))
                uvs, _ = self.quad(a0, a1, d0, d0, fh * 0.72, fh * 0.95)
                _poly(self.img, uvs, self.fogged(np.asarray(b['shop_color']) * lit, zc))
                if lk.night:
                    _poly(self.emit, uv, np.array([0.55, 0.5, 0.4]) * self.emit_gain(zc))
                    _poly(self.emit, uvs, np.asarray(b['shop_color']) * 0.6 * self.emit_gain(zc))
        if len(j) == 0:
            return
        fx, fy = float(b['win_fx']), float(b['win_fy'])
        ws0 = s0 + (j + 0.5 - fx / 2) * cw
        ws1 = s0 + (j + 0.5 + fx / 2) * cw
        wh0 = (i + 0.5 - fy / 2) * fh + 0.3
        wh1 = (i + 0.5 + fy / 2) * fh + 0.3
        ok = ws0 > cam.s + _NEAR
        if not ok.any():
            return
        ws0, ws1, wh0, wh1, j, i = ws0[ok], ws1[ok], wh0[ok], wh1[ok], j[ok], i[ok]
        s = np.stack([ws0, ws1, ws1, ws0], 1)
        hh = np.stack([wh0, wh0, wh1, wh1], 1)
        uv, _ = cam.project(s, np.full_like(s, d0), hh)
        # Per-window lit state: a deterministic hash of the building key and window index.
        hsh = (np.uint64(b['key']) ^ (j.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15))
               ^ (i.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)))
        hsh = (hsh * np.uint64(0xBF58476D1CE4E5B9)) >> np.uint64(40)
        on = (hsh % np.uint64(100)) < _LIT_PERCENT
        if lk.night:
            _poly(self.img, uv[~on], self.fogged(np.array([0.03, 0.03, 0.04]), zc))
            _poly(self.img, uv[on], np.array([0.9, 0.75, 0.45]))
            _poly(self.emit, uv[on], np.array([1.0, 0.80, 0.50]) * self.emit_gain(zc))
        else:
            glass = np.array([0.42, 0.55, 0.68]) if not lk.snow else np.array([0.35, 0.38, 0.42])
            frame = np.array([0.2, 0.22, 0.25])
            _poly(self.img, uv, self.fogged(glass * lit, zc))
            # Darker lower pane: gives the windows an inner structure by day.
            mid = 0.5 * (hh[:, :1] + hh[:, 2:3])
            uvl, _ = cam.project(s, np.full_like(s, d0), np.concatenate(
                [hh[:, :2], np.repeat(mid, 2, 1)], 1))
            _poly(self.img, uvl, self.fogged(frame * lit, zc))

    def emit_gain(self, z: float) -> float:
        return float(np.clip(1.2 - z / 140.0, 0.3, 1.0))

    def fence(self, f) -> None:
        side = float(f['side'])
        s0 = max(float(f['s0']), self.cam.s + _NEAR)
        d = side * float(f['d'])
        _, z = self.cam.ground(0.5 * (s0 + float(f['s1'])), d)
        uv, _ = self.quad(s0, float(f['s1']), d, d, 0, float(f['h']))
        col = np.asarray(f['color'])
        _poly(self.img, uv, self.fogged(col * (self.look.shade if side == self.sun else 1.0), z))
        if self.look.snow:
            uv2, _ = self.quad(s0, float(f['s1']), d, d, float(f['h']) - 0.12, float(f['h']))
            _poly(self.img, uv2, self.look.walk)

    def _billboard(self, s, d, h0, h1, half_w) -> tuple[np.ndarray | None, float]:
        """Screen rectangle of an upright object (facing the camera) or None."""
        cam = self.cam
        x, z = cam.ground(s, d)
        if z <= _NEAR:
            return None, z
        u = cam.cx + cam.f * x / z
        v0 = cam.cy - cam.f * (h0 - _CAM_H) / z
        v1 = cam.cy - cam.f * (h1 - _CAM_H) / z
        hw = cam.f * half_w / z
        return np.array([[u - hw, v0], [u + hw, v0], [u + hw, v1], [u - hw, v1]]), z

    def tree(self, t) -> None:
        cam, lk = self.cam, self.look
        s, d, h, r = float(t['s']), float(t['side']) * float(t['d']), float(t['h']), float(t['r'])
        trunk, z = self._billboard(s, d, 0, h - r * 0.8, max(0.15, 0.025 * h))
        if trunk is None:
            return
        bark = self.fogged(np.array([0.30, 0.22, 0.15]), z)
        _poly(self.img, trunk, bark)
        u, vtop = trunk[2, 0] - (trunk[2, 0] - trunk[3, 0]) / 2, trunk[2, 1]
        px = cam.f / z
        color = np.asarray(t['color'])
        if t['conifer']:
            tri = np.array([[u - r * px, vtop + 0.6 * r * px], [u + r * px, vtop + 0.6 * r * px],
                            [u, vtop - 1.6 * r * px]])
            col = color * 0.7
            if lk.snow:
                col = col * 0.6 + 0.35
            _poly(self.img, tri, self.fogged(col, z))
            return
        if lk.snow:  # bare deciduous tree: a few branches
            rr = np.random.default_rng(int(abs(s) * 100) + 7)
            thick = max(1, int(round(0.08 * px)))
            for _ in range(6):
                a = rr.uniform(-2.4, -0.7)
                ln = r * px * rr.uniform(0.6, 1.1)
                p1 = (int(u), int(vtop))
                p2 = (int(u + np.cos(a) * ln), int(vtop + np.sin(a) * ln))
                cv2.line(self.img, p1, p2, _col(bark), thick, cv2.LINE_AA)
            return
        lit = 1.0 if lk.night else 0.9
        for k, (ox, oy, sc) in enumerate(((0, 0, 1.0), (-0.45, 0.25, 0.7), (0.45, 0.2, 0.75))):
            c = color * (lit - 0.12 * k)
            centre = (float(u + ox * r * px), float(vtop - (0.3 - oy) * r * px))
            axes = (float(2 * r * px * sc), float(1.7 * r * px * sc))
            cv2.ellipse(self.img, (centre, axes, 0), _col(self.fogged(c, z)), -1, cv2.LINE_AA)

    def lamp(self, lp) -> None:
        s, d, h = float(lp['s']), float(lp['side']) * float(lp['d']), float(lp['h'])
        pole, z = self._billboard(s, d, 0, h, 0.09)
        if pole is None:
            return
        _poly(self.img, pole, self.fogged(np.array([0.25, 0.26, 0.28]), z))
        # Arm over the road and the lamp head.
        arm = -float(lp['side']) * 1.4
        head, _ = self._billboard(s, d + arm, h - 0.25, h, 0.35)
        arm_uv, _ = self.cam.project([s, s, s, s], [d, d + arm, d + arm, d],
                                     [h - 0.1, h - 0.1, h, h])
        _poly(self.img, arm_uv, self.fogged(np.array([0.25, 0.26, 0.28]), z))
        if head is None:
            return
        _poly(self.img, head, self.fogged(np.array([0.8, 0.8, 0.75]), z))
        if self.look.night:
            gain = self.emit_gain(z)
            _poly(self.emit, head, np.array([1.0, 0.85, 0.55]) * gain)
            c = head.mean(0)
            rad = float(np.clip(0.7 * self.cam.f / z, 1.5, 25))
            cv2.circle(self.emit, (int(c[0]), int(c[1])), int(rad),
                       _col(np.array([0.5, 0.4, 0.25]) * gain), -1, cv2.LINE_AA)
            # Light spilt on nearby facades and trees, and a pool of light on the ground.
            spill = float(np.clip(_LAMP_SPILL_M * self.cam.f / z, 1, 400))
            cv2.circle(self.light, (int(c[0]), int(c[1] + 0.5 * spill)), int(spill),
                       (_LAMP_SPILL,), -1, cv2.LINE_AA)
            x, zz = self.cam.ground(s, d + arm)
            if zz > _NEAR:
                cam = self.cam
                u, v = cam.cx + cam.f * x / zz, cam.cy + cam.f * _CAM_H / zz
                rx = cam.f * 6.0 / zz
                ry = cam.f * _CAM_H / zz * 6.0 / zz + 0.4 * rx
                cv2.ellipse(self.light, ((float(u), float(v)), (float(2 * rx), float(2 * ry)), 0),
                            (_LAMP_POOL,), -1, cv2.LINE_AA)

    def sign(self, g) -> None:
        s, d = float(g['s']), float(g['side']) * float(g['d'])
        h, w = float(g['h']), float(g['w'])
        pole, z = self._billboard(s, d, 0, h, 0.05)
        if pole is None:
            return
        _poly(self.img, pole, self.fogged(np.array([0.5, 0.5, 0.52]), z))
        panel, _ = self._billboard(s, d, h, h + 0.7 * w, w / 2)
        color = np.asarray(g['color'])
        _poly(self.img, panel, self.fogged(color, z))
        stripes = []
        for k in range(int(g['stripes'])):
            a = h + 0.7 * w * (0.2 + 0.25 * k)
            st, _ = self._billboard(s, d, a, a + 0.07 * w, w * 0.38)
            stripes.append(st)
            _poly(self.img, st, self.fogged(np.array([0.97, 0.97, 0.97]), z))
        if self.look.night and z < 60:  # retro-reflection of the headlights
            gain = float(np.clip(1.0 - z / 60.0, 0, 1)) * 0.9
            _poly(self.emit, panel, color * gain)
            for st in stripes:
                _poly(self.emit, st, np.array([1.0, 1.0, 1.0]) * gain)

    def car(self, c) -> None:
        s, d = float(c['s']), float(c['side']) * float(c['d'])
        color = np.asarray(c['color'])
        body, z = self._billboard(s, d, 0.3, 1.0, 0.9)
        if body is None:
            return
        _poly(self.img, body, self.fogged(color, z))
        cabin, _ = self._billboard(s, d, 1.0, 1.45, 0.65)
        _poly(self.img, cabin, self.fogged(np.array([0.15, 0.18, 0.22]), z))
        for ox in (-0.75, 0.75):
            wheel, _ = self._billboard(s, d + ox, 0.0, 0.35, 0.16)
            _poly(self.img, wheel, self.fogged(np.array([0.05, 0.05, 0.05]), z))
        if self.look.night and z < 50:  # rear reflectors
            for ox in (-0.7, 0.7):
                rl, _ = self._billboard(s, d + ox, 0.7, 0.85, 0.1)
                _poly(self.emit, rl, np.array([0.9, 0.05, 0.02]))

    def oncoming(self) -> None:
        """Night only: headlights of an oncoming car in the opposite lane (per frame)."""
        if self.rng.random() > 0.35:
            return
        z = self.rng.uniform(12.0, 90.0)
        s = self.cam.s + z
        for ox in (-0.75, 0.75):
            hl, zz = self._billboard(s, -_LANE + ox, 0.6, 0.75, 0.12)
            if hl is None:
                return
            c = hl.mean(0)
            rad = float(np.clip(0.22 * self.cam.f / zz, 1.5, 10))
            cv2.circle(self.emit, (int(c[0]), int(c[1])), int(rad), _col((1.0, 1.0, 0.95)),
                       -1, cv2.LINE_AA)


@functools.lru_cache(maxsize=4)
def _headlight_cone(h: int, w: int, cy: float, f: float) -> np.ndarray:
    """Illumination (h, w) of the ego vehicle's low-beam headlights on the road ahead."""
    v = np.arange(h, dtype=np.float32)[:, None]
    u = np.arange(w, dtype=np.float32)[None, :]
    below = np.maximum(v - cy, 0.5)
    z = f * _CAM_H / below  # ground depth of each row
    x = (u - w / 2.0) * z / f  # lateral offset of each pixel on the ground
    cone = np.exp(-(x / (1.0 + 0.22 * z)) ** 2) * np.exp(-z / 30.0) * (v > cy + 1)
    return (0.75 * cone).astype(np.float32)


def _finish(r: _Renderer, condition: str) -> np.ndarray:
    """Apply the condition's lighting, glow, colour grading and sensor noise."""
    img = r.img.astype(np.float32) / 255.0
    h, w = img.shape[:2]
    if condition == 'night':
        px = w / 320.0  # blur radii are tuned for 320 px wide images
        light = cv2.GaussianBlur(r.light, (0, 0), 6.0 * px)
        light += _NIGHT_CONE * _headlight_cone(h, w, r.cam.cy, r.cam.f)
        illum = _NIGHT_AMBIENT + light
        # The night sky is self-luminous (urban sky glow), not lit by the ambient light.
        sky = (r.img == r.sky).all(axis=2)
        illum[sky] = 1.0
        img = img * illum[..., None] * _NIGHT_TINT
        emit = r.emit.astype(np.float32) / 255.0
        glow = cv2.GaussianBlur(emit, (0, 0), 5.0 * px)
        img = np.maximum(img, emit * _NIGHT_EMIT) + _NIGHT_GLOW * glow
        img = cv2.GaussianBlur(img, (0, 0), 0.7 * px)
        # Sensor noise: signal-dependent shot noise plus read noise, slightly coloured.
        noise = r.rng.normal(0.0, 1.0, img.shape).astype(np.float32)
        img = img + noise * _NIGHT_NOISE * (0.4 + 0.6 * np.sqrt(np.clip(img, 0, 1)))
        img = np.clip(img, 0, 1) ** _NIGHT_GAMMA
    elif condition == 'winter':
        grey = img.mean(axis=2, keepdims=True)
        img = 0.45 * img + 0.55 * grey  # low saturation
        img = 0.85 * img + 0.12  # flat, low-contrast overcast light
        img = img + r.rng.normal(0.0, 0.012, img.shape).astype(np.float32)
        flakes = r.rng.random((h, w)) < 0.004
        img[flakes] = 0.95
    else:
        img = img + r.rng.normal(0.0, 0.008, img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255.0 + 0.5).astype(np.uint8)


def _jitter(img: np.ndarray, rng: np.random.Generator, shift_px: float, deg: float,
            scale: float) -> np.ndarray:
    """Small viewpoint change: random shift, rotation and scale about the image centre."""
    h, w = img.shape[:2]
    tx, ty = rng.uniform(-shift_px, shift_px, 2)
    ang = rng.uniform(-deg, deg)
    sc = 1.0 + rng.uniform(-scale, scale)
    m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), ang, sc)
    m[:, 2] += (tx, ty)
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------


def _traverse_id(condition: str, traverse_seed: int | None) -> int:
    return _CONDITION_TRAVERSE[condition] if traverse_seed is None else int(traverse_seed)


def _offsets(num_places: int, seed: int, traverse: int, along_track_jitter_m: float) -> np.ndarray:
    if along_track_jitter_m <= 0:
        return np.zeros(num_places)
    rng = np.random.default_rng([int(seed), int(traverse), 0x0FF5])
    return rng.uniform(-along_track_jitter_m, along_track_jitter_m, num_places)


def place_positions(num_places: int, seed: int = 0, place_spacing_m: float = DEFAULT_SPACING_M,
                    along_track_jitter_m: float = 0.0, condition: str = 'day',
                    traverse_seed: int | None = None) -> np.ndarray:
    """Return the (num_places, 2) x, y positions (m) of the camera for a traverse.

    Use the same arguments as :func:`render_route` to get the positions of its images.
    """
    _check(num_places, condition, place_spacing_m)
    trav = _traverse_id(condition, traverse_seed)
    s = np.arange(num_places) * place_spacing_m
    s = s + _offsets(num_places, seed, trav, along_track_jitter_m)
    world = _make_world(int(seed), float(num_places * place_spacing_m))
    base = np.arange(len(world.heading))
    i = (s + _BEHIND) / _DS
    return np.stack([np.interp(i, base, world.xy[:, 0]), np.interp(i, base, world.xy[:, 1])], 1)


def _check(num_places: int, condition: str, spacing: float) -> None:
    if condition not in CONDITIONS:
        raise ValueError(f'condition must be one of {CONDITIONS}, got {condition!r}')
    if int(num_places) < 1:
        raise ValueError(f'num_places must be >= 1, got {num_places}')
    if not spacing > 0:
        raise ValueError(f'place_spacing_m must be > 0, got {spacing}')


def render_place(index: int, num_places: int, condition: str = 'day', seed: int = 0,
                 size: tuple[int, int] = DEFAULT_SIZE, jitter_px: float = 0.0,
                 jitter_deg: float | None = None, jitter_scale: float | None = None,
                 traverse_seed: int | None = None,
                 place_spacing_m: float = DEFAULT_SPACING_M,
                 along_track_jitter_m: float = 0.0) -> np.ndarray:
    """Render image ``index`` of a traverse of :func:`render_route` (same arguments)."""
    _check(num_places, condition, place_spacing_m)
    if not 0 <= int(index) < int(num_places):
        raise IndexError(f'index {index} outside 0..{num_places - 1}')
    h, w = int(size[0]), int(size[1])
    if h < 16 or w < 16:
        raise ValueError(f'size must be at least 16x16, got {size}')
    trav = _traverse_id(condition, traverse_seed)
    world = _make_world(int(seed), float(num_places * place_spacing_m))
    cars = _make_cars(int(seed), trav, float(num_places * place_spacing_m))
    off = _offsets(num_places, seed, trav, along_track_jitter_m)[int(index)]
    s = int(index) * place_spacing_m + float(off)
    rng = np.random.default_rng([int(seed), trav, int(index), 0xF4A3E])
    cam = _Camera(world, s, (h, w), lateral=_LANE)
    r = _Renderer(world, cars, cam, _LOOKS[condition], rng)
    r.sky_and_ground()
    r.road()
    r.objects()
    if condition == 'night':
        r.oncoming()
    img = _finish(r, condition)
    if jitter_px > 0 or (jitter_deg or 0) > 0 or (jitter_scale or 0) > 0:
        deg = 0.3 * jitter_px if jitter_deg is None else jitter_deg
        sc = 0.008 * jitter_px if jitter_scale is None else jitter_scale
        img = _jitter(img, np.random.default_rng([int(seed), trav, int(index), 0x717]),
                      float(jitter_px), float(deg), float(sc))
    return img


def render_route(num_places: int = 200, condition: str = 'day', seed: int = 0,
                 size: tuple[int, int] = DEFAULT_SIZE, jitter_px: float = 0.0,
                 jitter_deg: float | None = None, jitter_scale: float | None = None,
                 traverse_seed: int | None = None,
                 place_spacing_m: float = DEFAULT_SPACING_M,
                 along_track_jitter_m: float = 0.0) -> list[np.ndarray]:
    """Render one traverse of the procedural route: ``num_places`` uint8 RGB (h, w, 3) images.

    Image ``i`` shows place ``i``, ``i * place_spacing_m`` metres along the route generated
    from ``seed`` (plus an along-track offset of at most ``along_track_jitter_m``).
    ``condition`` is ``'day'`` (reference), ``'night'`` or ``'winter'``. ``traverse_seed``
    selects sensor noise, parked cars, offsets and jitter; by default it is fixed per
    condition, so pass a different value for a second traverse under the same condition.
    ``jitter_px`` is the maximum image shift; rotation (``jitter_deg``, default
    ``0.3 * jitter_px`` degrees) and scale change (``jitter_scale``, default
    ``0.008 * jitter_px``) follow it unless given. Deterministic for fixed arguments.
    """
    _check(num_places, condition, place_spacing_m)
    return [render_place(i, num_places, condition, seed, size, jitter_px, jitter_deg,
                         jitter_scale, traverse_seed, place_spacing_m, along_track_jitter_m)
            for i in range(int(num_places))]


def _write_folder(folder: Path, images: list[np.ndarray], positions: np.ndarray) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, img in enumerate(images):
        p = folder / f'{i:06d}.png'
        if not cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f'could not write {p}')
        paths.append(p)
    lines = ['index,x,y'] + [f'{i},{x:.3f},{y:.3f}' for i, (x, y) in enumerate(positions)]
    (folder / 'positions.csv').write_text('\n'.join(lines) + '\n', encoding='utf-8')
    return paths


def write_demo_dataset(out_dir, num_places: int = 200, query_condition: str = 'night',
                       seed: int = 0, size: tuple[int, int] = DEFAULT_SIZE,
                       jitter_px: float = 4.0, along_track_jitter_m: float = 0.6,
                       place_spacing_m: float = DEFAULT_SPACING_M) -> dict:
    """Write a day reference traverse and a ``query_condition`` query traverse to ``out_dir``.

    Layout: ``out_dir/reference/000000.png ...`` and ``out_dir/query/000000.png ...``, each
    folder with a ``positions.csv`` (``index,x,y`` in metres). Query image ``i`` shows the
    same place as reference image ``i`` (viewpoint jitter and an along-track offset smaller
    than half the place spacing). Returns a dict with the folders, image paths, positions
    and the generation parameters.
    """
    if query_condition not in CONDITIONS:
        raise ValueError(f'query_condition must be one of {CONDITIONS}, got {query_condition!r}')
    if not 0 <= along_track_jitter_m < place_spacing_m / 2:
        raise ValueError('along_track_jitter_m must be in [0, place_spacing_m / 2)')
    t0 = time.perf_counter()
    out = Path(out_dir)
    query_traverse = 100 + _CONDITION_TRAVERSE[query_condition]
    ref_kw = dict(condition='day', seed=seed, size=size, traverse_seed=0,
                  place_spacing_m=place_spacing_m)
    qry_kw = dict(condition=query_condition, seed=seed, size=size, traverse_seed=query_traverse,
                  place_spacing_m=place_spacing_m, jitter_px=jitter_px,
                  along_track_jitter_m=along_track_jitter_m)
    ref_pos = place_positions(num_places, seed, place_spacing_m, 0.0, 'day', 0)
    qry_pos = place_positions(num_places, seed, place_spacing_m, along_track_jitter_m,
                              query_condition, query_traverse)
    ref_paths = _write_folder(out / 'reference', render_route(num_places, **ref_kw), ref_pos)
    qry_paths = _write_folder(out / 'query', render_route(num_places, **qry_kw), qry_pos)
    return {
        'root': out, 'reference_dir': out / 'reference', 'query_dir': out / 'query',
        'reference_images': ref_paths, 'query_images': qry_paths,
        'reference_positions': ref_pos, 'query_positions': qry_pos,
        'num_places': int(num_places), 'reference_condition': 'day',
        'query_condition': query_condition, 'seed': int(seed), 'size': tuple(size),
        'place_spacing_m': float(place_spacing_m), 'seconds': time.perf_counter() - t0,
    }
