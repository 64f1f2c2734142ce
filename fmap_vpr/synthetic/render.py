"""Rendering one frame of the route under a condition: day, night or winter."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.synthetic.camera import Camera
from fmap_vpr.synthetic.world import CAM_H, FAR, LANE, NEAR, ROAD_HALF, WALK, World

_SHIFT = 4  # fixed-point bits for cv2 polygon drawing
_SCALE = float(1 << _SHIFT)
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


def _poly(img: np.ndarray, pts: ArrayLike, color: ArrayLike) -> None:
    """Fill one polygon (or a (K, P, 2) batch) with anti-aliasing and sub-pixel precision."""
    pts = np.asarray(pts)
    if pts.ndim == 2:
        pts = pts[None]
    if len(pts) == 0:
        return
    p = np.clip(pts * _SCALE, -1e6, 1e6).astype(np.int32)
    cv2.fillPoly(img, list(p), _col(color), lineType=cv2.LINE_AA, shift=_SHIFT)


def _col(color: ArrayLike) -> tuple[float, ...]:
    c = np.clip(np.asarray(color, dtype=np.float64) * 255.0, 0, 255)
    return tuple(float(x) for x in c)


@dataclass(frozen=True)
class Look:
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


LOOKS = {
    'day': Look(sky_top=(0.25, 0.50, 0.90), sky_horizon=(0.70, 0.82, 0.95),
                 hills=(0.45, 0.55, 0.55), verge=(0.33, 0.50, 0.20), walk=(0.68, 0.66, 0.62),
                 road=(0.36, 0.36, 0.38), marking=(0.95, 0.95, 0.92), fog=(0.72, 0.80, 0.90),
                 fog_dist=600.0, shade=0.62, shadows=True, snow=False, night=False),
    'night': Look(sky_top=(0.03, 0.04, 0.09), sky_horizon=(0.22, 0.17, 0.18),
                   hills=(0.10, 0.10, 0.14), verge=(0.33, 0.50, 0.20), walk=(0.68, 0.66, 0.62),
                   road=(0.36, 0.36, 0.38), marking=(0.95, 0.95, 0.92), fog=(0.0, 0.0, 0.0),
                   fog_dist=120.0, shade=0.9, shadows=False, snow=False, night=True),
    'winter': Look(sky_top=(0.66, 0.68, 0.70), sky_horizon=(0.82, 0.83, 0.84),
                    hills=(0.78, 0.79, 0.82), verge=(0.93, 0.94, 0.96), walk=(0.88, 0.89, 0.91),
                    road=(0.74, 0.74, 0.76), marking=(0.80, 0.80, 0.80),
                    fog=(0.80, 0.81, 0.83), fog_dist=110.0, shade=0.85, shadows=False,
                    snow=True, night=False),
}


class Renderer:
    """Draws one frame: albedo (reflectance under the condition's light) + emissive light."""

    def __init__(self, world: World, cars: np.ndarray, cam: Camera, look: Look,
                 rng: np.random.Generator) -> None:
        self.world, self.cars, self.cam, self.look, self.rng = world, cars, cam, look, rng
        h, w = cam.h, cam.w
        self.img = np.zeros((h, w, 3), np.uint8)
        # the night's light sources and the light they spill (None by day)
        self.emit: np.ndarray | None = np.zeros((h, w, 3), np.uint8) if look.night else None
        self.light: np.ndarray | None = np.zeros((h, w), np.float32) if look.night else None
        self.sun = float(world.sun)

    # -- helpers ------------------------------------------------------------------------

    def fogged(self, color: ArrayLike, z: float | np.ndarray) -> np.ndarray:
        """Blend ``color`` at depth ``z`` with the condition's fog colour."""
        a = float(np.exp(-max(float(z), 0.0) / self.look.fog_dist))
        return a * np.asarray(color, np.float32) + (1 - a) * np.asarray(self.look.fog, np.float32)

    def quad(self, s0: float, s1: float, d0: float, d1: float, h0: float,
             h1: float) -> tuple[np.ndarray, np.ndarray]:
        """Project the quad (s0, d0, h0) (s1, d1, h0) (s1, d1, h1) (s0, d0, h1)."""
        s = np.array([s0, s1, s1, s0])
        d = np.array([d0, d1, d1, d0])
        hh = np.array([h0, h0, h1, h1])
        return self.cam.project(s, d, hh)

    # -- background ---------------------------------------------------------------------

    def sky_and_ground(self) -> None:
        """Draw the sky gradient, the hill line and the ground."""
        h, w, cy = self.cam.h, self.cam.w, self.cam.cy
        lk = self.look
        rows = np.arange(h, dtype=np.float32)[:, None]
        t = np.clip(rows / max(cy, 1), 0, 1) ** 1.5
        sky = (1 - t) * np.array(lk.sky_top, np.float32) + t * np.array(lk.sky_horizon, np.float32)
        self.img[:] = (np.broadcast_to(sky[:, None, :], (h, w, 3)) * 255).astype(np.uint8)
        self.sky = self.img.copy()  # pixels still equal to this at the end show the sky
        if self.emit is not None:  # night: a few stars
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
        """Draw the road surface, pavements and lane markings ahead of the camera."""
        cam, lk = self.cam, self.look
        s = cam.s + np.concatenate([np.linspace(NEAR, 12, 12), np.geomspace(12.5, FAR, 24)])

        def strip(d0: float, d1: float, color: ArrayLike, ss: np.ndarray = s) -> None:
            a, _ = cam.project(ss, np.full_like(ss, d0), 0.0)
            b, _ = cam.project(ss, np.full_like(ss, d1), 0.0)
            _poly(self.img, np.concatenate([a, b[::-1]]), color)

        for side in (-1, 1):
            strip(side * ROAD_HALF, side * (ROAD_HALF + WALK), lk.walk)
            strip(side * ROAD_HALF, side * (ROAD_HALF + 0.25), np.array(lk.walk) * 0.8)
        strip(-ROAD_HALF, ROAD_HALF, lk.road)
        if lk.snow:  # snow banks on the road edges, dark wet tyre tracks in each lane
            for side in (-1, 1):
                strip(side * (ROAD_HALF - 0.8), side * ROAD_HALF, lk.walk)
                for track in (LANE - 0.8, LANE + 0.8):
                    strip(side * (track - 0.25), side * (track + 0.25), (0.48, 0.48, 0.50))
        # Lane markings: centre dashes every 9 m, edge lines; snow hides most of them.
        first = np.floor((cam.s + NEAR) / 9.0) * 9.0
        dashes = []
        for s0 in np.arange(first, cam.s + 70.0, 9.0):
            a0, a1 = max(s0, cam.s + NEAR), s0 + 3.0
            if a1 <= a0:
                continue
            uv, _ = self.quad(a0, a1, -0.08, -0.08, 0, 0)
            uv2, _ = self.quad(a0, a1, 0.08, 0.08, 0, 0)
            dashes.append(np.concatenate([uv[:2], uv2[1::-1]]))
        if not lk.snow:
            if dashes:
                _poly(self.img, np.array(dashes), lk.marking)
            for side in (-1, 1):
                strip(side * (LANE + 1.05), side * (LANE + 1.2), lk.marking)
        if self.look.shadows:
            self.ground_shadows()

    def ground_shadows(self) -> None:
        """Darken the ground where buildings and trees cast shadows (sun from one side)."""
        cam = self.cam
        mask = np.zeros((cam.h, cam.w), np.uint8)
        b = self.visible(self.world.buildings, 's0', 's1')
        lean = 0.55  # shadow length per metre of height, across the road
        for row in b[b['side'] == self.sun]:
            s0, s1 = max(row['s0'], cam.s + NEAR), row['s1']
            d = float(row['side']) * row['d']
            reach = d - float(row['side']) * min(row['h'] * lean, row['d'] + ROAD_HALF)
            uv, _ = self.quad(s0, s1, d, d, 0, 0)
            uv2, _ = self.quad(s0 + 2.0, s1 + 2.0, reach, reach, 0, 0)
            _poly(mask, np.concatenate([uv[:2], uv2[1::-1]]), (1.0,))
        t = self.visible(self.world.trees, 's', 's')
        for row in t:
            d = float(row['side']) * (row['d'] - 0.5 * row['h'] * lean * self.sun * row['side'])
            x, z = cam.ground(row['s'] + 1.0, d)
            if z <= NEAR:
                continue
            u, v = cam.cx + cam.f * x / z, cam.cy + cam.f * CAM_H / z
            rx, ry = cam.f * row['r'] * 1.2 / z, cam.f * CAM_H / z * row['r'] / z * 1.2
            cv2.ellipse(mask, ((float(u), float(v)), (float(2 * rx), float(max(2 * ry, 1))), 0),
                        (1,), -1, cv2.LINE_AA)
        sel = mask > 0
        self.img[sel] = (self.img[sel] * 0.55).astype(np.uint8)

    # -- objects ------------------------------------------------------------------------

    def visible(self, arr: np.ndarray, k0: str, k1: str) -> np.ndarray:
        """Return the rows of ``arr`` whose span [k0, k1] lies in the visible range ahead."""
        s = self.cam.s
        return arr[(arr[k1] > s + NEAR) & (arr[k0] < s + FAR)]

    def objects(self) -> None:
        """Draw all objects far to near (painter's algorithm)."""
        items = []
        for row in self.visible(self.world.buildings, 's0', 's1'):
            items.append((max(row['s0'], self.cam.s + NEAR), 0, row))
        for row in self.visible(self.world.fences, 's0', 's1'):
            items.append((max(row['s0'], self.cam.s + NEAR) - 0.01, 1, row))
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

    def building(self, b: np.void) -> None:
        """Draw one building: facade, side wall, roof, windows and shop sign."""
        cam, lk = self.cam, self.look
        side = float(b['side'])
        s0c = max(float(b['s0']), cam.s + NEAR)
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
        if b['s0'] > cam.s + NEAR:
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

    def windows(self, b: np.void, s0c: float, d0: float, zc: float | np.ndarray,
                lit: float) -> None:
        """Draw the window grid of a facade (lit ones glow at night)."""
        cam, lk = self.cam, self.look
        s0, s1, h = float(b['s0']), float(b['s1']), float(b['h'])
        floors = int(h // float(b['floor_h']))
        ncol = max(int((s1 - s0) // float(b['win_w'])), 1)
        cw = (s1 - s0) / ncol
        fh = float(b['floor_h'])
        grid_j, grid_i = np.meshgrid(np.arange(ncol), np.arange(floors))
        j, i = grid_j.ravel(), grid_i.ravel()
        if b['shop']:  # ground floor is a shop front with a sign band
            keep = i > 0
            j, i = j[keep], i[keep]
            a0, a1 = max(s0 + 0.5, s0c), s1 - 0.5
            if a1 > a0:
                uv, _ = self.quad(a0, a1, d0, d0, 0.3, fh * 0.7)
                shop = (0.15, 0.18, 0.22) if not lk.night else (0.05, 0.05, 0.06)
                _poly(self.img, uv, self.fogged(np.array(shop), zc))
                uvs, _ = self.quad(a0, a1, d0, d0, fh * 0.72, fh * 0.95)
                _poly(self.img, uvs, self.fogged(np.asarray(b['shop_color']) * lit, zc))
                if self.emit is not None:  # night
                    _poly(self.emit, uv, np.array([0.55, 0.5, 0.4]) * self.emit_gain(zc))
                    _poly(self.emit, uvs, np.asarray(b['shop_color']) * 0.6 * self.emit_gain(zc))
        if len(j) == 0:
            return
        fx, fy = float(b['win_fx']), float(b['win_fy'])
        ws0 = s0 + (j + 0.5 - fx / 2) * cw
        ws1 = s0 + (j + 0.5 + fx / 2) * cw
        wh0 = (i + 0.5 - fy / 2) * fh + 0.3
        wh1 = (i + 0.5 + fy / 2) * fh + 0.3
        ok = ws0 > cam.s + NEAR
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
        if self.emit is not None:  # night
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

    def emit_gain(self, z: float | np.ndarray) -> float:
        """Return the brightness of a light source at depth ``z`` (farther ones are dimmer)."""
        return float(np.clip(1.2 - z / 140.0, 0.3, 1.0))

    def fence(self, f: np.void) -> None:
        """Draw one fence segment."""
        side = float(f['side'])
        s0 = max(float(f['s0']), self.cam.s + NEAR)
        d = side * float(f['d'])
        _, z = self.cam.ground(0.5 * (s0 + float(f['s1'])), d)
        uv, _ = self.quad(s0, float(f['s1']), d, d, 0, float(f['h']))
        col = np.asarray(f['color'])
        _poly(self.img, uv, self.fogged(col * (self.look.shade if side == self.sun else 1.0), z))
        if self.look.snow:
            uv2, _ = self.quad(s0, float(f['s1']), d, d, float(f['h']) - 0.12, float(f['h']))
            _poly(self.img, uv2, self.look.walk)

    def _billboard(self, s: float, d: float, h0: float, h1: float,
                   half_w: float) -> tuple[np.ndarray | None, float]:
        """Screen rectangle of an upright object (facing the camera) or None."""
        cam = self.cam
        x, depth = cam.ground(s, d)
        z = float(depth)
        if z <= NEAR:
            return None, z
        u = cam.cx + cam.f * x / z
        v0 = cam.cy - cam.f * (h0 - CAM_H) / z
        v1 = cam.cy - cam.f * (h1 - CAM_H) / z
        hw = cam.f * half_w / z
        return np.array([[u - hw, v0], [u + hw, v0], [u + hw, v1], [u - hw, v1]]), z

    def tree(self, t: np.void) -> None:
        """Draw one tree (conifer or broadleaf; bare in winter)."""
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

    def lamp(self, lp: np.void) -> None:
        """Draw one street lamp (and its light pool and glow at night)."""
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
        if self.emit is not None and self.light is not None:  # night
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
            if zz > NEAR:
                cam = self.cam
                u, v = cam.cx + cam.f * x / zz, cam.cy + cam.f * CAM_H / zz
                rx = cam.f * 6.0 / zz
                ry = cam.f * CAM_H / zz * 6.0 / zz + 0.4 * rx
                cv2.ellipse(self.light, ((float(u), float(v)), (float(2 * rx), float(2 * ry)), 0),
                            (_LAMP_POOL,), -1, cv2.LINE_AA)

    def sign(self, g: np.void) -> None:
        """Draw one road sign (retro-reflecting at night)."""
        s, d = float(g['s']), float(g['side']) * float(g['d'])
        h, w = float(g['h']), float(g['w'])
        pole, z = self._billboard(s, d, 0, h, 0.05)
        if pole is None:
            return
        _poly(self.img, pole, self.fogged(np.array([0.5, 0.5, 0.52]), z))
        panel, _ = self._billboard(s, d, h, h + 0.7 * w, w / 2)
        if panel is None:  # at the pole's depth: never while the pole is seen
            return
        color = np.asarray(g['color'])
        _poly(self.img, panel, self.fogged(color, z))
        stripes = []
        for k in range(int(g['stripes'])):
            a = h + 0.7 * w * (0.2 + 0.25 * k)
            st, _ = self._billboard(s, d, a, a + 0.07 * w, w * 0.38)
            if st is None:  # as the panel
                continue
            stripes.append(st)
            _poly(self.img, st, self.fogged(np.array([0.97, 0.97, 0.97]), z))
        if self.emit is not None and z < 60:  # night: retro-reflection of the headlights
            gain = float(np.clip(1.0 - z / 60.0, 0, 1)) * 0.9
            _poly(self.emit, panel, color * gain)
            for st in stripes:
                _poly(self.emit, st, np.array([1.0, 1.0, 1.0]) * gain)

    def car(self, c: np.void) -> None:
        """Draw one parked car."""
        s, d = float(c['s']), float(c['side']) * float(c['d'])
        color = np.asarray(c['color'])
        body, z = self._billboard(s, d, 0.3, 1.0, 0.9)
        if body is None:
            return
        _poly(self.img, body, self.fogged(color, z))
        cabin, _ = self._billboard(s, d, 1.0, 1.45, 0.65)
        if cabin is not None:  # at the body's depth: always
            _poly(self.img, cabin, self.fogged(np.array([0.15, 0.18, 0.22]), z))
        for ox in (-0.75, 0.75):
            # off the body's line: on a bend a wheel may lie behind the near plane
            wheel, _ = self._billboard(s, d + ox, 0.0, 0.35, 0.16)
            if wheel is not None:
                _poly(self.img, wheel, self.fogged(np.array([0.05, 0.05, 0.05]), z))
        if self.emit is not None and z < 50:  # night: rear reflectors
            for ox in (-0.7, 0.7):
                rl, _ = self._billboard(s, d + ox, 0.7, 0.85, 0.1)
                if rl is not None:
                    _poly(self.emit, rl, np.array([0.9, 0.05, 0.02]))

    def oncoming(self) -> None:
        """Night only: headlights of an oncoming car in the opposite lane (per frame)."""
        assert self.emit is not None  # a night renderer has it
        if self.rng.random() > 0.35:
            return
        z = self.rng.uniform(12.0, 90.0)
        s = self.cam.s + z
        for ox in (-0.75, 0.75):
            hl, zz = self._billboard(s, -LANE + ox, 0.6, 0.75, 0.12)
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
    z = f * CAM_H / below  # ground depth of each row
    x = (u - w / 2.0) * z / f  # lateral offset of each pixel on the ground
    cone = np.exp(-(x / (1.0 + 0.22 * z)) ** 2) * np.exp(-z / 30.0) * (v > cy + 1)
    lit: np.ndarray = (0.75 * cone).astype(np.float32)
    return lit


def finish(r: Renderer, condition: str) -> np.ndarray:
    """Apply the condition's lighting, glow, colour grading and sensor noise."""
    img = r.img.astype(np.float32) / 255.0
    h, w = img.shape[:2]
    if condition == 'night':
        px = w / 320.0  # blur radii are tuned for 320 px wide images
        assert r.light is not None and r.emit is not None  # a night renderer has them
        light: np.ndarray = cv2.GaussianBlur(r.light, (0, 0), 6.0 * px)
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
    out: np.ndarray = (np.clip(img, 0, 1) * 255.0 + 0.5).astype(np.uint8)
    return out


def jitter(img: np.ndarray, rng: np.random.Generator, shift_px: float, deg: float,
            scale: float) -> np.ndarray:
    """Small viewpoint change: random shift, rotation and scale about the image centre."""
    h, w = img.shape[:2]
    tx, ty = rng.uniform(-shift_px, shift_px, 2)
    ang = rng.uniform(-deg, deg)
    sc = 1.0 + rng.uniform(-scale, scale)
    m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), ang, sc)
    m[:, 2] += (tx, ty)
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
