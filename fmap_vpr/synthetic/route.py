"""The route API: positions and rendered images of a traverse, and the demo image folders."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fmap_vpr.positions import write_positions_csv
from fmap_vpr.synthetic.camera import Camera
from fmap_vpr.synthetic.render import LOOKS, Renderer, finish, jitter
from fmap_vpr.synthetic.world import BEHIND, DS, LANE, make_cars, make_world

CONDITIONS = ('day', 'night', 'winter')
DEFAULT_SIZE = (240, 320)
DEFAULT_SPACING_M = 4.0
CONDITION_TRAVERSE = {'day': 0, 'night': 1, 'winter': 2}


def _traverse_id(condition: str, traverse_seed: int | None) -> int:
    return CONDITION_TRAVERSE[condition] if traverse_seed is None else int(traverse_seed)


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
    world = make_world(int(seed), float(num_places * place_spacing_m))
    base = np.arange(len(world.heading))
    i = (s + BEHIND) / DS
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
    world = make_world(int(seed), float(num_places * place_spacing_m))
    cars = make_cars(int(seed), trav, float(num_places * place_spacing_m))
    off = _offsets(num_places, seed, trav, along_track_jitter_m)[int(index)]
    s = int(index) * place_spacing_m + float(off)
    rng = np.random.default_rng([int(seed), trav, int(index), 0xF4A3E])
    cam = Camera(world, s, (h, w), lateral=LANE)
    r = Renderer(world, cars, cam, LOOKS[condition], rng)
    r.sky_and_ground()
    r.road()
    r.objects()
    if condition == 'night':
        r.oncoming()
    img = finish(r, condition)
    if jitter_px > 0 or (jitter_deg or 0) > 0 or (jitter_scale or 0) > 0:
        deg = 0.3 * jitter_px if jitter_deg is None else jitter_deg
        sc = 0.008 * jitter_px if jitter_scale is None else jitter_scale
        img = jitter(img, np.random.default_rng([int(seed), trav, int(index), 0x717]),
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
    write_positions_csv(folder / 'positions.csv', positions)
    return paths


@dataclass(frozen=True)
class Traverse:
    """One traverse of the procedural route: the arguments of :func:`render_route`."""

    condition: str = 'day'
    seed: int = 0
    size: tuple[int, int] = DEFAULT_SIZE
    traverse_seed: int | None = None
    jitter_px: float = 0.0
    along_track_jitter_m: float = 0.0
    place_spacing_m: float = DEFAULT_SPACING_M

    def render(self, index: int, num_places: int) -> np.ndarray:
        """Render image ``index`` (place ``index``) of a traverse of ``num_places``."""
        return render_place(index, num_places, self.condition, self.seed, self.size,
                            self.jitter_px, traverse_seed=self.traverse_seed,
                            place_spacing_m=self.place_spacing_m,
                            along_track_jitter_m=self.along_track_jitter_m)

    def positions(self, num_places: int) -> np.ndarray:
        """Return the (num_places, 2) x, y positions (m) of the images."""
        return place_positions(num_places, self.seed, self.place_spacing_m,
                               self.along_track_jitter_m, self.condition, self.traverse_seed)


def demo_traverses(query_condition: str = 'night', seed: int = 0,
                   size: tuple[int, int] = DEFAULT_SIZE, jitter_px: float = 4.0,
                   along_track_jitter_m: float = 0.6,
                   place_spacing_m: float = DEFAULT_SPACING_M) -> tuple[Traverse, Traverse]:
    """Return the demo's two traverses: a day reference and a ``query_condition`` query.

    The query has viewpoint jitter and an along-track offset smaller than half the place
    spacing, and other transient objects and noise: query image ``i`` shows place ``i``.
    """
    if query_condition not in CONDITIONS:
        raise ValueError(f'query_condition must be one of {CONDITIONS}, got {query_condition!r}')
    if not 0 <= along_track_jitter_m < place_spacing_m / 2:
        raise ValueError('along_track_jitter_m must be in [0, place_spacing_m / 2)')
    reference = Traverse('day', seed, size, 0, place_spacing_m=place_spacing_m)
    query = Traverse(query_condition, seed, size, 100 + CONDITION_TRAVERSE[query_condition],
                     jitter_px, along_track_jitter_m, place_spacing_m)
    return reference, query


def write_demo_dataset(out_dir: str | os.PathLike[str], num_places: int = 200,
                       query_condition: str = 'night',
                       seed: int = 0, size: tuple[int, int] = DEFAULT_SIZE,
                       jitter_px: float = 4.0, along_track_jitter_m: float = 0.6,
                       place_spacing_m: float = DEFAULT_SPACING_M) -> dict[str, Any]:
    """Write a day reference traverse and a ``query_condition`` query traverse to ``out_dir``.

    Layout: ``out_dir/reference/000000.png ...`` and ``out_dir/query/000000.png ...``, each
    folder with a ``positions.csv`` (``index,x,y`` in metres). Query image ``i`` shows the
    same place as reference image ``i`` (viewpoint jitter and an along-track offset smaller
    than half the place spacing). Returns a dict with the folders, image paths, positions
    and the generation parameters.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    reference, query = demo_traverses(query_condition, seed, size, jitter_px,
                                      along_track_jitter_m, place_spacing_m)
    ref_pos, qry_pos = reference.positions(num_places), query.positions(num_places)
    ref_paths = _write_folder(out / 'reference', [reference.render(i, num_places)
                                                  for i in range(num_places)], ref_pos)
    qry_paths = _write_folder(out / 'query', [query.render(i, num_places)
                                              for i in range(num_places)], qry_pos)
    return {
        'root': out, 'reference_dir': out / 'reference', 'query_dir': out / 'query',
        'reference_images': ref_paths, 'query_images': qry_paths,
        'reference_positions': ref_pos, 'query_positions': qry_pos,
        'num_places': int(num_places), 'reference_condition': 'day',
        'query_condition': query_condition, 'seed': int(seed), 'size': tuple(size),
        'place_spacing_m': float(place_spacing_m), 'seconds': time.perf_counter() - t0,
    }
