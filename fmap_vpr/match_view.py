"""A picture of one match: the query frame beside the reference it matched, annotated.

What a person debugging place recognition looks at (``~/match_image`` of the recognition
node, for RViz2, rqt_image_view and Foxglove): the query on the left, the best reference on
the right (read from the database's source image folder or bag, else a grey placeholder),
a border green for an accepted match and red otherwise, and a text band with the reference
index, similarity, quality, threshold and the mask in use, over a strip with one column per
feature map of the layer (bright = kept by the mask, dark = removed).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import PlaceMatch

#: Height (px) of each image panel; the width follows the query's aspect.
PANEL_HEIGHT = 240
#: Height (px) of the text band and of the mask strip below the panels.
BAND_HEIGHT = 44
STRIP_HEIGHT = 8
BORDER = 4
ACCEPTED_RGB = (40, 200, 60)
REJECTED_RGB = (220, 50, 40)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
#: JPEG decoding at 1/2, 1/4, 1/8 scale (the DCT does it: far cheaper than a full decode).
_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


@dataclass(frozen=True)
class MaskView:
    """The maps a match used: ``kept`` indices of ``num_maps``, named ``label``."""

    label: str
    kept: np.ndarray | None
    num_maps: int


def fit_height(image: np.ndarray, height: int) -> np.ndarray:
    """Return ``image`` (uint8 RGB) scaled to ``height`` rows, aspect kept (area filter)."""
    h, w = image.shape[:2]
    width = max(1, round(w * height / h))
    if (h, w) == (height, width):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def placeholder(height: int, width: int, text: str) -> np.ndarray:
    """Return a grey panel saying ``text`` (the reference image is not available)."""
    panel = np.full((height, width, 3), 64, np.uint8)
    cv2.putText(panel, text, (8, height // 2), _FONT, 0.5, (200, 200, 200), 1, cv2.LINE_AA)
    return panel


def _label(panel: np.ndarray, text: str) -> None:
    cv2.rectangle(panel, (0, 0), (min(panel.shape[1], 9 * len(text) + 10), 22), (0, 0, 0),
                  cv2.FILLED)
    cv2.putText(panel, text, (5, 16), _FONT, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def mask_strip(mask: MaskView, width: int, height: int = STRIP_HEIGHT) -> np.ndarray:
    """One column per feature map, stretched to ``width``: bright kept, dark removed."""
    kept = np.zeros(mask.num_maps, bool)
    if mask.kept is None:
        kept[:] = True
    else:
        kept[np.asarray(mask.kept, dtype=np.int64)] = True
    columns = np.where(kept, 230, 40).astype(np.uint8)
    cols = columns[np.minimum(np.arange(width) * mask.num_maps // width, mask.num_maps - 1)]
    return np.repeat(np.repeat(cols[None, :, None], height, axis=0), 3, axis=2)


def draw_match(query: np.ndarray, reference: np.ndarray | None, match: PlaceMatch,
               mask: MaskView, threshold: float, stamp: float | None = None,
               panel_height: int = PANEL_HEIGHT,
               missing: str = 'reference image not available') -> np.ndarray:
    """Return the match picture (uint8 RGB): query | reference, text band, mask strip.

    ``reference`` None draws a placeholder of the query's size saying ``missing``. Each panel is
    ``panel_height`` rows; the picture is ``panel_height + BAND_HEIGHT + STRIP_HEIGHT`` rows
    and twice the scaled query's width.
    """
    left = fit_height(np.ascontiguousarray(query[:, :, :3]), panel_height).copy()
    width = left.shape[1]
    if reference is None:
        right = placeholder(panel_height, width, missing)
    else:
        right = fit_height(reference, panel_height)
        right = np.ascontiguousarray(cv2.resize(right, (width, panel_height),
                                                interpolation=cv2.INTER_AREA)
                                     if right.shape[1] != width else right.copy())
    colour = ACCEPTED_RGB if match.accepted else REJECTED_RGB
    cv2.rectangle(right, (0, 0), (width - 1, panel_height - 1), colour, BORDER)
    _label(left, 'query' if stamp is None else f'query t={stamp:.2f}')
    _label(right, f'reference #{match.reference_index}')
    band = np.zeros((BAND_HEIGHT, 2 * width, 3), np.uint8)
    verdict = 'ACCEPTED' if match.accepted else 'rejected'
    cv2.putText(band, f'#{match.reference_index}  similarity {match.similarity:.3f}  quality '
                f'{match.quality:.3f}  {verdict} (threshold {threshold:g})', (6, 17), _FONT,
                0.45, colour, 1, cv2.LINE_AA)
    kept = mask.num_maps if mask.kept is None else len(mask.kept)
    cv2.putText(band, f'mask {mask.label}: {kept}/{mask.num_maps} maps', (6, 37), _FONT, 0.45,
                (220, 220, 220), 1, cv2.LINE_AA)
    return np.vstack([np.hstack([left, right]), band, mask_strip(mask, 2 * width)])


class ReferenceImages:
    """The database's reference images, looked up by row, scaled to ``height`` rows.

    From an image folder source a file is read per request (the last few are kept). From a
    bag source the whole bag is read once on a background thread (started by the first
    request) into JPEG thumbnails keyed by stamp; until then, and for a database that
    records no readable source, :meth:`get` returns None.
    """

    def __init__(self, db: ReferenceDatabase, height: int = PANEL_HEIGHT,
                 log: Callable[[str], object] | None = None) -> None:
        self.db = db
        self.height = height
        self.log = log
        self.source = dict(db.metadata.get('source') or {})
        self._paths: list[Path] | None = None
        self._thumbs: dict[float, bytes] = {}
        self._recent: dict[int, np.ndarray] = {}
        self._loader: threading.Thread | None = None
        self.problem = '' if self.source.get('kind') in ('images', 'bag') else \
            'the database records no image folder or bag'

    def get(self, row: int, wait: bool = False) -> np.ndarray | None:
        """Return reference ``row`` as uint8 RGB of :attr:`height` rows, or None.

        ``wait``: from a bag, wait until it is read (a figure, not a node's frame).
        """
        if self.problem:
            return None
        if wait and self.source['kind'] == 'bag':
            self._from_bag(row)
            if self._loader is not None:
                self._loader.join()
        if row in self._recent:
            return self._recent[row]
        try:
            image = (self._from_folder(row) if self.source['kind'] == 'images'
                     else self._from_bag(row))
        except (OSError, FmapVprError) as exc:
            self._fail(str(exc))
            return None
        if image is not None:
            if len(self._recent) >= 8:
                self._recent.pop(next(iter(self._recent)))
            self._recent[row] = image
        return image

    @property
    def missing(self) -> str:
        """What a placeholder says now (loading, or why there is no image)."""
        if self._loader is not None and self._loader.is_alive():
            return 'loading the reference images...'
        return self.problem or 'reference image not available'

    def _fail(self, reason: str) -> None:
        self.problem = f'cannot read the reference images: {reason}'
        if self.log is not None:
            self.log(self.problem + '; match_image shows a placeholder')

    def _from_folder(self, row: int) -> np.ndarray | None:
        from fmap_vpr.images import list_images, read_image
        if self._paths is None:
            self._paths = list_images(self.source['path'])
            if len(self._paths) != len(self.db):
                raise FmapVprError(f'{self.source["path"]} holds {len(self._paths)} images, '
                                   f'the database {len(self.db)}')
        size = (self.db.source_image or {}).get('size') or (0, 0)
        reduce = next((r for r in (8, 4, 2) if int(size[1]) // r >= self.height), 1)
        path = self._paths[row]
        bgr = cv2.imread(str(path), _REDUCED[reduce]) if reduce > 1 else None
        image = read_image(path) if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return fit_height(image, self.height)

    def _from_bag(self, row: int) -> np.ndarray | None:
        if self._loader is None:
            self._loader = threading.Thread(target=self._load_bag, name='fmap_vpr_references',
                                            daemon=True)
            self._loader.start()
        data = self._thumbs.get(round(float(np.asarray(self.db.stamps)[row]), 6))
        bgr = None if data is None else cv2.imdecode(np.frombuffer(data, np.uint8),
                                                     cv2.IMREAD_COLOR)
        return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _load_bag(self) -> None:
        # Imported here: the bag readers cost a node's start 0.35 s, and only a subscribed
        # match_image of a bag-built database needs them.
        from fmap_vpr.bags.reader import read_bag_frames
        wanted = {round(float(s), 6) for s in np.asarray(self.db.stamps)}
        try:
            for frame in read_bag_frames(self.source['path'], self.source.get('topic')):
                key = round(float(frame.stamp), 6)
                if key in wanted:
                    small = cv2.cvtColor(fit_height(frame.image, self.height),
                                         cv2.COLOR_RGB2BGR)
                    self._thumbs[key] = cv2.imencode('.jpg', small,
                                                     [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
        except (OSError, FmapVprError) as exc:
            self._fail(str(exc))
