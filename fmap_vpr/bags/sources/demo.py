"""The embedded demo route (:mod:`fmap_vpr.synthetic`) as a dataset: rendered frame by frame.

No image files: each frame is rendered when the converter asks for it and written straight
to the bag, with its exact position (metres, ``map`` frame) as ``/ground_truth/pose``.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from fmap_vpr.bags.sources.base import Selection, Source, SourceFrame, synthetic_stamp_ns
from fmap_vpr.errors import FmapVprError
from fmap_vpr.positions import PositionFrame
from fmap_vpr.synthetic.route import Traverse, demo_traverses

TRAVERSES = ('reference', 'query')


@dataclass
class DemoRouteSource(Source):
    """``num_places`` frames of one traverse of the demo route, at ``fps``."""

    traverse: Traverse = field(default_factory=Traverse)
    num_places: int = 200
    fps: float = 10.0

    def __len__(self) -> int:
        """Return the number of places."""
        return self.num_places

    def frames(self, selection: Selection) -> Iterator[SourceFrame]:
        """Yield the selected places, rendered lazily, with their positions."""
        xy = self.traverse.positions(self.num_places)
        for index in range(self.num_places):
            if selection.past_end(index):
                return
            if selection.keep(index):
                yield SourceFrame(index, synthetic_stamp_ns(index, self.fps),
                                  functools.partial(self.traverse.render, index, self.num_places),
                                  position=(float(xy[index, 0]), float(xy[index, 1]), 0.0))


def demo_source(traverse: str = 'reference', condition: str = 'night', num_places: int = 200,
                seed: int = 0, fps: float = 10.0, size: tuple[int, int] | None = None
                ) -> DemoRouteSource:
    """Return the demo's day ``reference`` or its ``query`` traverse under ``condition``.

    ``size`` (height, width) renders smaller (or larger) images than the default 240x320.
    """
    if traverse not in TRAVERSES:
        raise FmapVprError(f'traverse must be one of {TRAVERSES}, got {traverse!r}')
    reference, query = demo_traverses(condition, seed, *(() if size is None else (size,)))
    chosen = reference if traverse == 'reference' else query
    return DemoRouteSource(
        'demo', Path(f'demo-route/{traverse}'), position_frame=PositionFrame.metric(),
        traverse=chosen,
        num_places=int(num_places), fps=fps,
        custom={'traverse': traverse, 'condition': chosen.condition, 'seed': str(seed),
                'fps': f'{fps:g}'})
