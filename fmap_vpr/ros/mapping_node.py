"""mapping_node: build the reference database on the robot while it drives the route.

Images, paired with positions as the calibration node pairs them (or without positions),
become keyframes by distance, time or count; a worker describes them, and ``output_db`` is
written atomically every ``save_period`` s, on ``~/save`` and at shutdown, continuing or
appending a session of an existing map. What it does: docs/teach_and_repeat.md; topics and
parameters: docs/ros_nodes.md.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
import traceback
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.subscription import Subscription
from sensor_msgs.msg import CompressedImage, Image
from std_srvs.srv import Trigger

from fmap_vpr.backbones import DEFAULT_BACKBONE
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.describe import source_metadata
from fmap_vpr.errors import FmapVprError, StartupError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.image_messages import image_message_to_rgb
from fmap_vpr.mapping import (
    SKIP_REASONS,
    KeyframeRule,
    KeyframeSelector,
    MapBuilder,
    MapFrameRule,
    map_local_layer,
)
from fmap_vpr.position_messages import POSITION_SOURCES, PositionConverter, tracked_frame_of
from fmap_vpr.positions import PositionFrame
from fmap_vpr.rig import declare_offsets, rig_of_source
from fmap_vpr.ros import diagnostics as diag
from fmap_vpr.ros.calibration_node import POSITION_MESSAGES
from fmap_vpr.ros.images import subscribe_images
from fmap_vpr.ros.lifecycle import ManagedNode, NodeLogic, PlainNode
from fmap_vpr.ros.node_parameters import MAPPING
from fmap_vpr.ros.parameters import NodeParameters
from fmap_vpr.ros.qos import CALIBRATION_IMAGE_QOS, POSITION_QOS
from fmap_vpr.ros.startup import run_node
from fmap_vpr.ros.sync import InterpolatingSynchroniser, Pair, stamp_to_sec
from fmap_vpr.threads import limit_threads, thread_budget

NODE_NAME = 'mapping_node'
#: Keyframes waiting to be described; beyond this the newest are dropped (counted).
MAX_PENDING_KEYFRAMES = 64
#: A keyframe to describe: stamp, frame index, image message, position, yaw.
Keyframe = tuple[float, int, Any, np.ndarray | None, float | None]


class MappingLogic(NodeLogic):
    """The mapping node's behaviour, shared by the plain and the managed node."""

    # ----------------------------------------------------------------- parameters
    def _declare(self) -> None:
        params = self.params = NodeParameters(self)
        params.declare_all(MAPPING)
        self._image_sub: Subscription | None = None
        self._pos_sub: Subscription | None = None
        self._worker: threading.Thread | None = None

    # ----------------------------------------------------------------- lifecycle steps
    def _configure(self) -> None:
        """Load the extractor and any existing map, create the worker, timers, service."""
        p = self.params
        if not p['output_db']:
            raise StartupError('parameter output_db is not set (the database to write)')
        self._path = Path(p['output_db'])
        try:  # the rig geometry is checked now, not at the first position
            declare_offsets(None if p['position_source'] == 'none'
                            else rig_of_source(p['position_source']),
                            p['antenna_offset'], p['camera_offset'])
        except FmapVprError as exc:
            raise StartupError(f'rig geometry: {exc}') from None
        existing = None
        if self._path.exists():
            try:
                existing = ReferenceDatabase.load(self._path)
            except FmapVprError as exc:
                raise StartupError(f'output_db {self._path} exists but cannot be continued: '
                                   f'{exc}') from None
            if existing.other_layers:
                raise StartupError(f'output_db {self._path} holds layers '
                                   f'{", ".join(existing.layers)}: the mapping node writes '
                                   'one layer')
        self._existing = existing
        self.extractor = self._make_extractor(p, existing)
        self._lock = threading.Lock()
        self._counts = dict(images_in=0, positions_in=0, rejected_positions=0,
                            rejected_images=0, dropped_keyframes=0, duplicate_frames=0,
                            failures=0, saves=0)
        self._last_error = self._last_position_error = self._last_failure = ''
        self._last_save = ''
        self._camera_frame = ''
        self._last_image_stamp: float | None = None
        self._image_count = 0
        self._warned_frame = False
        self._selector = KeyframeSelector(KeyframeRule(
            p['keyframe_spacing'], p['keyframe_period'], p['keyframe_every']))
        self._sync = InterpolatingSynchroniser(p['max_position_gap'])
        self._source = {'kind': 'live', 'node': self.get_fully_qualified_name(),
                        'session': p['session'], 'position_source': p['position_source']}
        self._converter: PositionConverter | None = None
        self.builder: MapBuilder | None = None
        self._frame_rule = MapFrameRule(p['position_source'], p['navsat_origin'], self._path)
        try:
            frame = self._frame_rule.known(existing)
        except FmapVprError as exc:
            raise StartupError(str(exc)) from None
        if p['position_source'] == 'none' or frame is not None:
            self._start_map(frame)
        self._jobs: queue.Queue[Keyframe | None] = queue.Queue()
        self._worker = threading.Thread(target=self._work, name='fmap_vpr_mapping',
                                        daemon=True)
        self._worker.start()
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._srv = self.create_service(Trigger, '~/save', self._on_save)
        self._save_timer = self.create_timer(p['save_period'], lambda: self.save('period'))
        self._diag_timer = self.create_timer(p['diagnostics_period'], self._publish_diagnostics)
        self._configured = True

    def _activate(self) -> None:
        p = self.params
        images = self._image_sub = subscribe_images(
            self, p['image_type'], p['compressed_suffix'], self._on_image, CALIBRATION_IMAGE_QOS)
        where = 'no positions'
        if p['position_source'] != 'none':
            positions = self._pos_sub = self.create_subscription(
                POSITION_MESSAGES[p['position_source']], p['position_topic'],
                self._on_position, POSITION_QOS)
            where = (f'{p["position_source"]} ({POSITION_SOURCES[p["position_source"]]}) on '
                     f'{positions.topic_name}')
        rule = self._selector.rule
        every = (f'{rule.spacing:g} m of path' if p['position_source'] != 'none' else
                 f'{rule.period:g} s' if rule.period > 0 else f'{rule.every} frame(s)')
        self.get_logger().info(
            f'ready: mapping images on {images.topic_name} with {where}, a keyframe '
            f'every {every}, into {self._path.resolve()} ({self._map_state()}), saved every '
            f'{p["save_period"]:g} s, on ~/save and at shutdown')

    def _deactivate(self) -> None:
        for sub in (self._image_sub, self._pos_sub):
            if sub is not None:
                self.destroy_subscription(sub)
        self._image_sub = self._pos_sub = None

    def _cleanup(self) -> None:
        """Describe the keyframes in hand, write the map, free everything."""
        self._deactivate()
        self._jobs.put(None)
        worker, self._worker = self._worker, None
        if worker is not None and worker.is_alive() and threading.current_thread() is not worker:
            worker.join(timeout=60.0)
        self.save('shutdown')
        self.destroy_timer(self._save_timer)
        self.destroy_timer(self._diag_timer)
        self.destroy_service(self._srv)
        self.destroy_publisher(self._diag_pub)
        self._configured = False

    # ----------------------------------------------------------------- set-up helpers
    def _make_extractor(self, p: NodeParameters, existing: ReferenceDatabase | None
                        ) -> FeatureExtractor:
        meta = existing.metadata if existing is not None else {}
        crop = p['crop'] if p['crop'] is not None else meta.get('crop', (0, 0))
        threads = limit_threads(thread_budget(p['num_threads']))
        backbone = p['backbone'] or meta.get('backbone') or DEFAULT_BACKBONE
        try:
            # one pass gives both outputs: the pooled descriptor and the local ones
            local = map_local_layer(p['local'], backbone, existing)[0]
            extractor = FeatureExtractor(
                backbone, p['layer'] or meta.get('layer') or None, weights=p['weights'] or None,
                crop=(int(crop[0]), int(crop[1])),
                overlap=bool(meta.get('overlap', True)), batch_size=1, runtime=p['runtime'],
                num_threads=threads, pooling=p['pooling'] or meta.get('pooling') or None,
                local_layer=local or None)
            if existing is not None:
                existing.check_extractor(extractor.metadata())
        except FmapVprError as exc:
            raise StartupError(str(exc)) from None
        h, w = extractor.input_size  # warm up: the first keyframe is not slower
        extractor.describe([np.zeros((h + sum(extractor.crop), w, 3), dtype=np.uint8)])
        self.get_logger().info(
            f'describing keyframes with {extractor.backbone}/{extractor.layer} '
            f'({extractor.num_maps} maps), pooling {extractor.pooling}, local descriptors '
            f'{extractor.local_layer or "none"}, crop {tuple(extractor.crop)}, runtime '
            f'{getattr(extractor.runtime, "name", "torch")} ({threads} threads)')
        return extractor

    def _start_map(self, frame: PositionFrame | None) -> None:
        """Create the converter and the map builder once the frame is known."""
        p = self.params
        try:
            if frame is not None:
                self._converter = PositionConverter(frame, p['position_source'],
                                                    p['require_pose_frame'])
            rig = declare_offsets(rig_of_source(p['position_source']), p['antenna_offset'],
                                  p['camera_offset']) if frame is not None else None
            self.builder = MapBuilder(dict(self.extractor.metadata(), source=self._source),
                                      frame, p['session'], self._existing, rig,
                                      self.extractor.local_layer)
        except FmapVprError as exc:
            raise StartupError(f'output_db {self._path}: {exc}') from None
        last = self.builder.last_keyframe
        if last is not None and self.builder.continued is not None:
            # Frame indices go on from the stream's count or after the last stored one,
            # whichever is later: a replay from the start keeps its indices.
            self._selector.resume(last[0], last[1], self.builder.stored_distance)

    def _map_state(self) -> str:
        if self.builder is None:
            return 'a new map, in the frame of the first position'
        if self._existing is None:
            return 'a new map'
        if self.builder.continued is not None:
            return (f'continuing session {self.params["session"] or "(unnamed)"} after '
                    f'{len(self.builder.continued)} stored keyframes')
        return (f'appending session {self.params["session"]!r} to {len(self._existing)} '
                f'references of sessions {", ".join(self._existing.session_names)}')

    # ----------------------------------------------------------------- callbacks
    def _on_image(self, msg: Image | CompressedImage) -> None:
        stamp = stamp_to_sec(msg.header.stamp)
        with self._lock:
            self._counts['images_in'] += 1
            self._camera_frame = msg.header.frame_id
            if stamp == self._last_image_stamp:
                self._counts['duplicate_frames'] += 1
                return
            self._last_image_stamp = stamp
            index = self._image_count
            self._image_count += 1
            if self.params['position_source'] == 'none':
                self._offer(stamp, (index, msg), None)
            else:
                self._offer_pairs(self._sync.add_image(stamp, (index, msg)))

    def _on_position(self, msg: Any) -> None:
        try:
            if self._converter is None:
                frame = self._frame_rule.first(msg)
                self.get_logger().info(f'new map in the {frame.describe()}')
                self._start_map(frame)
            converter = self._converter
            assert converter is not None, 'the map starts with its first position'
            position = converter(msg)
            yaw = converter.yaw(msg)
            builder = self.builder
            tracked = tracked_frame_of(msg)
            if builder is not None and builder.rig is not None and tracked \
                    and builder.rig.frame != tracked:  # the child frame the source names
                builder.rig = dataclasses.replace(builder.rig, frame=tracked)
        except (FmapVprError, StartupError) as exc:
            with self._lock:
                self._counts['rejected_positions'] += 1
                self._last_position_error = str(exc)
            self.get_logger().warning(f'position ignored: {exc}', throttle_duration_sec=5.0)
            return
        with self._lock:
            self._counts['positions_in'] += 1
            warn = bool(converter.other_frames) and not self._warned_frame
            self._warned_frame = self._warned_frame or warn
            # the yaw travels as (cos, sin): interpolated through the shorter arc
            self._offer_pairs(self._sync.add_position(stamp_to_sec(msg.header.stamp),
                                                      np.concatenate([position, [
                                                          np.cos(yaw), np.sin(yaw)]])))
        if warn:
            self.get_logger().warning(
                f'poses in frame {next(iter(converter.other_frames))!r}, the map in '
                f'{converter.frame.frame_id!r}: used as they are (require_pose_frame '
                'false)')

    def _offer_pairs(self, pairs: Iterable[Pair]) -> None:
        # The lock is held.
        for pair in pairs:
            c, s = pair.position[3:]
            yaw = float(np.arctan2(s, c)) if np.isfinite(c + s) and c * c + s * s > 1e-12 \
                else None
            self._offer(pair.stamp, pair.image, pair.position[:3], yaw)

    def _offer(self, stamp: float, item: tuple[int, Any], position: np.ndarray | None,
               yaw: float | None = None) -> None:
        # The lock is held: the keyframe decision is cheap, the description is the worker's.
        if self._selector.offer(stamp, position):
            return
        if self._jobs.qsize() >= MAX_PENDING_KEYFRAMES:
            self._counts['dropped_keyframes'] += 1
            return
        index, msg = item
        last = self.builder.last_keyframe if self.builder is not None else None
        if last is not None:
            index = max(index, last[2] + 1)
        self._jobs.put((stamp, index, msg, position, yaw))

    # ----------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            stamp, index, msg, position, yaw = job
            builder = self.builder
            assert builder is not None, 'keyframes are selected once the map has begun'
            try:
                rgb = image_message_to_rgb(msg)
                if 'source_image' not in builder.metadata:  # as build-db records it
                    builder.metadata = source_metadata(self.extractor, self._source,
                                                       rgb.shape[1], rgb.shape[0])
                pooled, local = self.extractor.describe_frame(rgb)
                builder.add(pooled, stamp, index, position, yaw, local)
            except FmapVprError as exc:
                with self._lock:
                    self._counts['rejected_images'] += 1
                    self._last_error = str(exc)
                self.get_logger().warning(f'keyframe rejected: {exc}',
                                          throttle_duration_sec=1.0)
            except Exception as exc:  # noqa: BLE001 - a fault must not end the worker
                where = traceback.extract_tb(exc.__traceback__)[-1:]
                text = (f'{type(exc).__name__} while describing a keyframe: {exc}'
                        + (f' (at {where[0].filename}:{where[0].lineno})' if where else ''))
                with self._lock:
                    self._counts['failures'] += 1
                    self._last_failure = text
                self.get_logger().error(text)

    # ----------------------------------------------------------------- saving
    def save(self, why: str) -> str:
        """Write output_db if keyframes were added; return what happened (one line)."""
        builder = self.builder
        if builder is None:
            return 'nothing to save yet (no position received, so no frame for the map)'
        try:
            db = builder.save(self._path)
        except (OSError, FmapVprError) as exc:
            self.get_logger().error(f'cannot write {self._path}: {exc}')
            return f'cannot write {self._path}: {exc}'
        if db is None:
            return f'{self._path} is up to date ({len(builder)} references)'
        with self._lock:
            self._counts['saves'] += 1
            self._last_save = f'{time.strftime("%H:%M:%S")} ({why})'
        text = (f'saved {self._path} ({why}): {len(db)} references, {builder.added} keyframes '
                f'this run, {self._selector.distance:.1f} {db.position_frame.units} mapped, '
                f'fingerprint {db.fingerprint}')
        self.get_logger().info(text)
        return text

    def _on_save(self, request: Trigger.Request, response: Trigger.Response
                 ) -> Trigger.Response:
        response.message = self.save('service')
        response.success = not response.message.startswith('cannot')
        return response

    # ----------------------------------------------------------------- diagnostics
    def status(self) -> dict[str, Any]:
        """Return the counters, keyframes, distance and skips (also for tests)."""
        with self._lock:
            values: dict[str, Any] = dict(self._counts)
            values.update({f'skipped_{k}': v for k, v in self._selector.skipped.items()})
            stats = self._sync.stats
            values.update(unpaired_gap=stats.gap, unpaired_before_positions=stats.before_track,
                          pending_keyframes=self._jobs.qsize(),
                          distance_mapped=round(self._selector.distance, 3),
                          last_save=self._last_save, last_error=self._last_error,
                          last_position_error=self._last_position_error,
                          last_failure=self._last_failure)
        builder = self.builder
        values['keyframes_this_run'] = builder.added if builder is not None else 0
        values['references'] = len(builder) if builder is not None else 0
        values['session'] = self.params['session']
        return values

    def diagnostic_status(self) -> tuple[int, str, dict[str, Any]]:
        """Return (level, message, values) of the node's state now."""
        v = self.status()
        skipped = ', '.join(f'{v[f"skipped_{k}"]} {k}' for k in SKIP_REASONS
                            if v[f'skipped_{k}'])
        message = (f'{v["references"]} references ({v["keyframes_this_run"]} this run), '
                   f'{v["distance_mapped"]:g} mapped; skipped: {skipped or "none"}; '
                   f'{v["unpaired_gap"]} frames in position gaps')
        level = diag.OK
        if v['failures'] or v['last_error'].startswith('cannot write'):
            level = diag.ERROR
        elif (v['images_in'] and self.params['position_source'] != 'none'
              and not v['positions_in']):
            topic = (self._pos_sub.topic_name if self._pos_sub is not None
                     else self.params['position_topic'])
            level, message = diag.WARN, (f'no positions on {topic}: nothing mapped '
                                         f'({v["rejected_positions"]} refused)')
        elif v['dropped_keyframes'] or v['rejected_images']:
            level = diag.WARN
        return level, message, v

    def _publish_diagnostics(self) -> None:
        level, message, values = self.diagnostic_status()
        status = diag.make_status(diag.status_name(self, 'mapping'), self._camera_frame, level,
                                  message, values)
        self._diag_pub.publish(diag.make_array(self.get_clock().now().to_msg(), status))


class MappingNode(MappingLogic, PlainNode):
    """Build a reference database live (keyword arguments go to :class:`rclpy.node.Node`)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters, configure and activate."""
        super().__init__(node_name, **kwargs)


class ManagedMappingNode(MappingLogic, ManagedNode):
    """The same as a lifecycle (managed) node."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters; configure/activate come as lifecycle transitions."""
        super().__init__(node_name, **kwargs)


def main(args: list[str] | None = None) -> int:
    """Console script ``mapping_node [--managed]``."""
    return run_node(MappingNode, NODE_NAME, args, managed=ManagedMappingNode)


if __name__ == '__main__':
    raise SystemExit(main())
