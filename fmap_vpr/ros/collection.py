"""The calibration node's collection: selected frames, their pairs, counters and state.

ROS-free (stamps in seconds, positions as arrays): the node feeds it under its lock and
reads from it what it publishes and reports; tests drive it without rclpy.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import Enum

import numpy as np

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.methods import CalibrationPairs, MethodResult
from fmap_vpr.ros.sync import InterpolatingSynchroniser, Pair
from fmap_vpr.triplets import STREAM_TRUE_REFERENCE_MODES, find_true_references


class CollectionState(Enum):
    """Where a collection is: idle, collecting pairs, calibrating, done or failed."""

    IDLE = 'idle'
    COLLECTING = 'collecting'
    CALIBRATING = 'calibrating'
    DONE = 'done'
    FAILED = 'failed'


@dataclass
class CollectionCounts:
    """What happened to the input since start-up (these survive ``~/recalibrate``)."""

    images_in: int = 0
    positions_in: int = 0
    rejected_images: int = 0
    rejected_positions: int = 0
    unpaired: int = 0
    unpaired_gap: int = 0
    unpaired_before_positions: int = 0
    rejected_pairs: int = 0
    dropped_frames: int = 0
    duplicate_frames: int = 0
    failures: int = 0
    calibrations: int = 0

    def as_dict(self) -> dict[str, int]:
        """Return the counters by name."""
        return asdict(self)


@dataclass(frozen=True)
class CollectionSettings:
    """How frames are selected and paired (the node's parameters of the same names)."""

    num_pairs: int
    stride: int = 1
    skip_frames: int = 0
    pair_tolerance: float = 0.0
    stall_timeout: float = 10.0
    max_position_gap: float = 1.0


class References:
    """The true reference of a position in a DB: nearest position, or nearest frame index.

    With ``by_index`` a position's x is a frame index (route poses), matched against the
    DB's route x or its frame indices; distances are then in frames, else in the DB's units.
    """

    def __init__(self, db: ReferenceDatabase, by_index: bool) -> None:
        """Serve ``db``."""
        self.db = db
        self.by_index = by_index
        positions = db.positions if db.positions is not None else np.zeros((len(db), 3))
        route_db = db.has_positions and db.position_frame.kind == 'route'
        self._positions = positions
        self._frames = positions[:, 0] if route_db else np.asarray(db.indices)
        self.units = 'frames' if by_index else db.position_frame.units

    def nearest(self, position: np.ndarray) -> tuple[int, float]:
        """Return the true reference row of ``position`` and how far it is."""
        if self.by_index:
            found = find_true_references('index', query_frames=[position[0]],
                                         reference_frames=self._frames)
        else:
            found = find_true_references('position', query_positions=position[None],
                                         reference_positions=self._positions)
        return int(found.indices[0]), float(found.distances[0])

    def truth(self, true_indices: np.ndarray, positions: np.ndarray,
              tolerance: float) -> np.ndarray:
        """Return (T, N): the references within ``tolerance`` of each pair, and its own."""
        truth = np.zeros((len(true_indices), len(self.db)), dtype=bool)
        truth[np.arange(len(true_indices)), true_indices] = True
        if tolerance > 0:
            if self.by_index:
                truth |= np.abs(self._frames[None, :] - positions[:, :1]) <= tolerance
            else:
                d = np.linalg.norm(self._positions[None, :, :] - positions[:, None, :],
                                   axis=2)
                truth |= d <= tolerance
        return truth


def true_reference_by_index(mode: str, pose_source: bool, db: ReferenceDatabase) -> bool:
    """Return True when ``mode`` (``auto`` or a stream mode) finds references by frame index.

    ``auto``: by index for poses in the ``route`` frame or a DB without positions. Raises
    FmapVprError when the mode cannot work with this source and DB.
    """
    if mode == 'auto':
        return pose_source and (not db.has_positions or db.position_frame.kind == 'route')
    if mode not in STREAM_TRUE_REFERENCE_MODES:
        raise FmapVprError(f'true_reference must be auto or one of '
                           f'{", ".join(STREAM_TRUE_REFERENCE_MODES)}, got {mode!r}')
    if mode == 'position' and not db.has_positions:
        raise FmapVprError('true_reference position: the reference database has no positions')
    if mode == 'index' and not pose_source:
        raise FmapVprError('true_reference index needs a pose position_source (x = frame '
                           'index), not navsat')
    return mode == 'index'


@dataclass(frozen=True)
class Calibrated:
    """A collection's calibration: the method's result and the counters when it ended.

    ``pairs`` is the number of pairs calibrated with, ``number`` the calibrations since
    start-up (this one included), ``counts`` and ``position_error`` the collection's
    :class:`CollectionCounts` and last refused position then.
    """

    result: MethodResult
    pairs: int
    number: int
    counts: dict[str, int]
    position_error: str
    max_position_gap: float

    @property
    def mask(self) -> FeatureMask:
        """Return the calibrated mask."""
        return self.result.mask

    def summary(self, where: str = '') -> str:
        """Return the log line: maps kept, the method's words, ``where``, input refused.

        ``where`` says where the mask was written (``', written to PATH'``; '' if not).
        """
        mask, counts = self.mask, self.counts
        why = f' ({self.result.why})' if self.result.why else ''
        return (f'calibrated {mask.label}: {mask.kept.size}/{mask.num_maps} maps kept from '
                f'{self.pairs} pairs{why}{where}; rejected: {counts["rejected_pairs"]} pairs '
                f'beyond pair_tolerance, {counts["unpaired_gap"]} frames in position gaps > '
                f'{self.max_position_gap:g} s, {counts["unpaired_before_positions"]} frames '
                f'before the first position, {counts["rejected_positions"]} positions '
                f'({self.position_error or "none"}), {counts["rejected_images"]} images')


@dataclass
class CalibrationCollection:
    """One collection of calibration pairs after another, with what was refused and why.

    :meth:`start` begins a new collection (a new ``generation``: work of an older one is
    ignored); images and positions go in through :meth:`add_image` / :meth:`add_position`,
    which return the pairs to describe; :meth:`add_pair` takes a described pair and returns
    the :class:`~fmap_vpr.methods.CalibrationPairs` once ``num_pairs`` are in.
    """

    settings: CollectionSettings
    references: References
    state: CollectionState = CollectionState.IDLE
    generation: int = 0
    counts: CollectionCounts = field(default_factory=CollectionCounts)
    frame_count: int = 0            # images seen in this collection
    selected: int = 0               # frames picked by skip/stride in this collection
    pooled: list[dict[str, np.ndarray]] = field(default_factory=list)
    local: list[np.ndarray] = field(default_factory=list)
    true_indices: list[int] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    stamps: list[float] = field(default_factory=list)
    nearest_rejected: float = math.inf   # closest reference of a rejected pair
    last_position_error: str = ''
    last_error: str = ''
    last_failure: str = ''
    last_failure_time: float | None = None
    last_image_stamp: float | None = None
    last_progress: float = 0.0
    last_image: float = 0.0
    sync: InterpolatingSynchroniser = field(init=False)

    def __post_init__(self) -> None:
        """Create the synchroniser."""
        self.sync = InterpolatingSynchroniser(self.settings.max_position_gap)

    def start(self, now: float) -> None:
        """Forget the current collection (pairs, positions, stamps) and start a new one."""
        self.generation += 1
        self.state = CollectionState.COLLECTING
        self.frame_count = self.selected = 0
        self.last_image_stamp = None
        self.pooled, self.true_indices, self.positions, self.stamps = [], [], [], []
        self.local = []
        self.sync.reset()
        self.last_progress = now

    def stop(self) -> None:
        """End the collection: work still in flight is ignored."""
        self.generation += 1

    def current(self, generation: int) -> bool:
        """Return True when ``generation`` is the collection in progress."""
        return generation == self.generation

    def collecting(self, generation: int) -> bool:
        """Return True while collection ``generation`` takes pairs."""
        return self.current(generation) and self.state is CollectionState.COLLECTING

    def add_image(self, stamp: float, image: object, now: float) -> list[Pair]:
        """Count an image; select every ``stride``-th one after ``skip_frames``; pair it."""
        s = self.settings
        self.counts.images_in += 1
        self.last_image = now
        if self.state is not CollectionState.COLLECTING:
            return []
        if stamp == self.last_image_stamp:
            self.counts.duplicate_frames += 1
            return []
        self.last_image_stamp = stamp
        k = self.frame_count
        self.frame_count += 1
        if k == s.skip_frames and not self.pooled:
            self.last_progress = now  # the stall clock starts after skipping
        if k < s.skip_frames or (k - s.skip_frames) % s.stride:
            return []
        self.selected += 1
        return self._synced(self.sync.add_image(stamp, image))

    def add_position(self, stamp: float, position: np.ndarray) -> list[Pair]:
        """Count a position; pair it while collecting."""
        self.counts.positions_in += 1
        if self.state is not CollectionState.COLLECTING:
            return []
        return self._synced(self.sync.add_position(stamp, position))

    def reject_position(self, error: str) -> None:
        """Count a position that could not be used."""
        self.counts.rejected_positions += 1
        self.last_position_error = error

    def _synced(self, pairs: list[Pair]) -> list[Pair]:
        stats = self.sync.stats
        self.counts.unpaired = stats.unmatched
        self.counts.unpaired_gap = stats.gap
        self.counts.unpaired_before_positions = stats.before_track
        return pairs

    def beyond_tolerance(self, distance: float) -> bool:
        """Return True (and count it) when a pair's reference is beyond the tolerance."""
        tolerance = self.settings.pair_tolerance
        if tolerance > 0 and distance > tolerance:
            self.counts.rejected_pairs += 1
            self.nearest_rejected = min(self.nearest_rejected, distance)
            return True
        return False

    def reject_image(self, error: str) -> None:
        """Count a selected frame that could not be decoded or described."""
        self.counts.rejected_images += 1
        self.last_error = error

    def add_pair(self, generation: int, pooled: dict[str, np.ndarray], true_index: int,
                 position: np.ndarray, stamp: float, now: float,
                 local: np.ndarray | None = None) -> CalibrationPairs | None:
        """Add a described pair; return every pair once there are ``num_pairs``.

        ``local``: the frame's local descriptors (re-ranking; every pair or none).

        A pair of an older collection, or one arriving while not collecting, is ignored.
        The state is then ``calibrating``.
        """
        if not self.collecting(generation):
            return None
        self.pooled.append(pooled)
        if local is not None:
            self.local.append(local)
        self.true_indices.append(int(true_index))
        self.positions.append(np.asarray(position, dtype=np.float64))
        self.stamps.append(float(stamp))
        self.last_progress = now
        if len(self.pooled) < self.settings.num_pairs:
            return None
        self.state = CollectionState.CALIBRATING
        true = np.asarray(self.true_indices, dtype=np.int64)
        return CalibrationPairs(
            {k: np.stack([x[k] for x in self.pooled]) for k in self.pooled[0]}, true,
            truth=self.references.truth(true, np.stack(self.positions),
                                        self.settings.pair_tolerance),
            stamps=list(self.stamps),
            local=np.stack(self.local) if self.local else None)

    def calibrated(self, generation: int) -> bool:
        """Record a calibration of ``generation``; False if that collection was abandoned."""
        if not self.current(generation):
            return False
        self.state = CollectionState.DONE
        self.counts.calibrations += 1
        return True

    def finish(self, generation: int, result: MethodResult, pairs: int) -> Calibrated | None:
        """Record ``result``, the calibration of ``generation`` with ``pairs`` pairs.

        Returns it with the counters now; None (nothing recorded) when that collection was
        abandoned meanwhile.
        """
        if not self.calibrated(generation):
            return None
        return Calibrated(result, pairs, self.counts.calibrations, self.counts.as_dict(),
                          self.last_position_error, self.settings.max_position_gap)

    def failed(self, generation: int, error: str = '') -> None:
        """Record that calibrating ``generation`` failed (``error``: an expected one)."""
        if error:
            self.last_error = error
        if self.current(generation):
            self.state = CollectionState.FAILED

    def fault(self, text: str, now: float) -> None:
        """Record an unexpected fault (shown as ERROR for a while)."""
        self.counts.failures += 1
        self.last_failure, self.last_failure_time = text, now

    def stall_reason(self, now: float, image_topic: str, position_topic: str,
                     position_source: str) -> str:
        """Why the collection makes no progress ('' while it does, or when not collecting)."""
        s = self.settings
        if self.state is not CollectionState.COLLECTING:
            return ''
        if now - self.last_progress < s.stall_timeout:
            return ''
        c = self.counts
        units = self.references.units
        idle = f'no pair for {now - self.last_progress:.1f} s'
        if c.images_in == 0:
            return f'{idle}: no images on {image_topic}'
        images_stopped = now - self.last_image >= s.stall_timeout
        if self.frame_count <= s.skip_frames and not images_stopped:
            return ''  # still skipping the first frames as configured: not a stall
        if c.positions_in == 0 and c.rejected_positions == 0:
            return f'{idle}: no positions ({position_source}) on {position_topic}'
        if c.positions_in == 0:
            return (f'{idle}: every position on {position_topic} is refused '
                    f'({c.rejected_positions}, last: {self.last_position_error})')
        reasons = []
        if images_stopped:
            reasons.append(f'no image for {now - self.last_image:.1f} s on {image_topic} '
                           f'({self.frame_count} this collection, {s.skip_frames} skipped)')
        if c.rejected_pairs:
            reasons.append(f'{c.rejected_pairs} frames have no reference within '
                           f'pair_tolerance {s.pair_tolerance:g} {units} (nearest '
                           f'{self.nearest_rejected:.1f} {units}): the database does not '
                           'cover where the query is')
        if c.unpaired_gap:
            reasons.append(f'{c.unpaired_gap} frames fall in position gaps longer than '
                           f'max_position_gap {s.max_position_gap:g} s '
                           f'(last {self.sync.stats.last_gap:.2f} s)')
        if c.unpaired_before_positions:
            reasons.append(f'{c.unpaired_before_positions} frames are older than every '
                           'position received')
        if c.rejected_positions:
            reasons.append(f'{c.rejected_positions} positions refused (last: '
                           f'{self.last_position_error})')
        if c.rejected_images:
            reasons.append(f'{c.rejected_images} images undecodable ({self.last_error})')
        if c.dropped_frames:
            reasons.append(f'{c.dropped_frames} selected frames dropped: describing them lags '
                           'behind the camera (raise stride, or calibrate fewer layers)')
        if self.sync.pending:
            reasons.append(f'{self.sync.pending} frames wait for a position stamped after '
                           'them (positions behind the images?)')
        return f'{idle}: ' + ('; '.join(reasons) if reasons else
                              'frames arrive but none is selected yet')
