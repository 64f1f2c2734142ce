"""calibration_node: collect query frames with positions, calibrate, publish the mask.

Every ``stride``-th image is paired with the position interpolated at its stamp, gets its
true reference in the database, and is described; once ``num_pairs`` pairs are in, the
chosen method (:mod:`fmap_vpr.methods`: ``paper``, ``auto``, ``feml``) calibrates and the
mask is published (latched) on ``feature_mask`` and written to ``mask_file``;
``~/recalibrate`` starts a new collection. The collection itself is
:class:`~fmap_vpr.ros.collection.CalibrationCollection`; topics, parameters and what the
diagnostics say are in docs/ros_nodes.md.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CompressedImage, Image, NavSatFix
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

from fmap_vpr.errors import FmapVprError, StartupError
from fmap_vpr.image_messages import BitDepth, image_message_to_rgb
from fmap_vpr.mask import FeatureMask
from fmap_vpr.methods import CalibrationPairs, MethodSettings, calibrate
from fmap_vpr.pipeline import matching_database, negative_candidates
from fmap_vpr.position_messages import POSITION_SOURCES, PositionConverter
from fmap_vpr.positions import PositionFrame
from fmap_vpr.ros import diagnostics as diag
from fmap_vpr.ros.collection import (
    CalibrationCollection,
    CollectionSettings,
    CollectionState,
    References,
    true_reference_by_index,
)
from fmap_vpr.ros.images import subscribe_images
from fmap_vpr.ros.lifecycle import ManagedNode, NodeLogic, PlainNode
from fmap_vpr.ros.mask_msg import mask_to_msg
from fmap_vpr.ros.node_parameters import CALIBRATION
from fmap_vpr.ros.parameters import NodeParameters
from fmap_vpr.ros.qos import CALIBRATION_IMAGE_QOS, MASK_QOS, POSITION_QOS
from fmap_vpr.ros.startup import load_database_and_extractor, run_node
from fmap_vpr.ros.sync import Pair, stamp_to_sec

NODE_NAME = 'calibration_node'
#: ``position_source`` values and the message classes they subscribe.
POSITION_MESSAGES: dict[str, type] = {'navsat': NavSatFix, 'pose': PoseStamped,
                                      'pose_cov': PoseWithCovarianceStamped,
                                      'odometry': Odometry}
#: Selected frames waiting to be described; beyond this the newest are dropped (counted).
MAX_PENDING_FRAMES = 32
#: Seconds between two stall warnings in the log.
STALL_LOG_PERIOD_S = 10.0
#: Seconds cleanup waits for the worker to finish the frame or calibration in hand.
WORKER_STOP_TIMEOUT_S = 10.0


class CalibrationLogic(NodeLogic):
    """The calibration node's ROS wiring, shared by the plain and the managed node."""

    # ----------------------------------------------------------------- parameters
    def _declare(self) -> None:
        params = self.params = NodeParameters(self)
        params.declare_all(CALIBRATION)
        self._worker: threading.Thread | None = None
        self._image_sub: Any = None
        self._pos_sub: Any = None
        self.mask: FeatureMask | None = None

    # ----------------------------------------------------------------- lifecycle steps
    def _configure(self) -> None:
        """Load the DB and the extractor, check the settings, create publishers, the worker."""
        p = self.params
        # torch now, not in the background as the recognition node does: its resize kernel
        # from the first frame, so that no calibration pair is lost to a slow start (the
        # start itself is not urgent here: the node waits for 50 pairs).
        import torch  # noqa: F401
        self._depth = BitDepth(p['bit_depth'])
        loaded = load_database_and_extractor(
            self, p['reference_db'], p['backbone'], p['layer'], p['weights'], p['crop'],
            p['num_threads'], p['runtime'], p['pooling'], p['rerank'],
            feml=p['method'] == 'feml')
        self.db, self.extractor, self._rerank = loaded.db, loaded.extractor, loaded.rerank
        self.settings = self._method_settings()
        try:
            by_index = true_reference_by_index(p['true_reference'],
                                               p['position_source'] != 'navsat', self.db)
        except FmapVprError as exc:
            raise StartupError(f'{exc} ({p["reference_db"]})') from None
        self._converter = self._position_converter(by_index)
        self._lock = threading.Lock()
        self._jobs: queue.Queue[tuple[int, Pair] | None] = queue.Queue()
        self.collection = CalibrationCollection(
            CollectionSettings(p['num_pairs'], p['stride'], p['skip_frames'],
                               p['pair_tolerance'], p['stall_timeout'],
                               p['max_position_gap']),
            References(self.db, by_index))
        self._warned_frame = False
        self._camera_frame = ''
        self.mask = None
        self._mask_source = ''
        self._mask_pub = self._publisher(UInt8MultiArray, 'feature_mask', MASK_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._srv = self.create_service(Trigger, '~/recalibrate', self._on_recalibrate)
        self._diag_timer = self.create_timer(p['diagnostics_period'], self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name='fmap_vpr_calibration',
                                        daemon=True)
        self._worker.start()
        self._configured = True

    def _activate(self) -> None:
        """Subscribe to images and positions; publish a saved mask or start collecting."""
        p = self.params
        self._image_sub = subscribe_images(self, p['image_type'], p['compressed_suffix'],
                                           self._on_image, CALIBRATION_IMAGE_QOS)
        self._pos_sub = self.create_subscription(POSITION_MESSAGES[p['position_source']],
                                                 p['position_topic'], self._on_position,
                                                 POSITION_QOS)
        units = self.collection.references.units
        tolerance = f'{p["pair_tolerance"]:g} {units}' if p['pair_tolerance'] > 0 else 'off'
        by_index = self.collection.references.by_index
        self.get_logger().info(
            f'ready: images on {self._image_sub.topic_name}, {p["position_source"]} '
            f'({POSITION_SOURCES[p["position_source"]]}) on {self._pos_sub.topic_name} into '
            f'the {self._converter.frame.describe()}, true reference by '
            f'{"frame index" if by_index else "nearest position"}, pair tolerance '
            f'{tolerance}, max position gap {p["max_position_gap"]:g} s, {p["num_pairs"]} '
            f'pairs, stride {p["stride"]}, skip {p["skip_frames"]}, method {p["method"]} '
            f'({", ".join(self._layers)})')
        if self.mask is not None:  # re-activated: publish the mask again
            self._mask_pub.publish(mask_to_msg(self.mask))
        elif p['reuse_mask_file'] and self._publish_saved_mask():
            pass
        elif p['auto_start']:
            self.start_collection()

    def _deactivate(self) -> None:
        """Unsubscribe: no new pairs; the worker finishes what it holds."""
        for sub in (self._image_sub, self._pos_sub):
            if sub is not None:
                self.destroy_subscription(sub)
        self._image_sub = self._pos_sub = None

    def _cleanup(self) -> None:
        """Stop the worker (a running calibration is abandoned); free DB, network, topics."""
        self._deactivate()
        with self._lock:
            self.collection.stop()  # whatever the worker still finishes is ignored
        self._jobs.put(None)
        worker, self._worker = self._worker, None
        if worker is not None and worker.is_alive() and threading.current_thread() is not worker:
            worker.join(timeout=WORKER_STOP_TIMEOUT_S)
        self.destroy_timer(self._diag_timer)
        self.destroy_service(self._srv)
        self._destroy_publisher(self._mask_pub)
        self.destroy_publisher(self._diag_pub)
        self._configured = False

    # ----------------------------------------------------------------- settings
    def _method_settings(self) -> MethodSettings:
        """Return the method's settings; StartupError when its layers or negatives do not fit."""
        p = self.params
        self._layers = self._method_layers()
        try:
            negatives = negative_candidates(self.db, p['negative_frames'])
        except FmapVprError as exc:
            raise StartupError(f'parameter negative_frames: {exc}') from None
        layers = self._layers
        if p['method'] == 'feml':
            layers = [layers[0], self.extractor.spec.resolve_layer(p['feml_layers'][1])]
        return MethodSettings(p['method'], p['delta'], p['delta_mode'], seed=p['seed'],
                              exclusion=p['exclusion'], exclusion_m=p['exclusion_m'] or None,
                              num_negatives=p['num_negatives'], negative_candidates=negatives,
                              window=p['window'], layers=tuple(layers),
                              target_precision=p['target_precision'] or None,
                              rerank=self._rerank)

    def _method_layers(self) -> list[str]:
        """Return the layers the calibration frames are described at; StartupError if absent."""
        p = self.params
        spec_layer = self.extractor.spec.resolve_layer
        try:
            if p['method'] == 'auto':
                layers = [spec_layer(x) for x in (p['auto_layers'] or self.db.layers)]
            elif p['method'] == 'feml':
                if not p['feml_layers']:
                    raise StartupError('method feml needs feml_layers [filter, extraction]')
                layers = [spec_layer(x) for x in p['feml_layers']]
                if layers[0] == layers[1]:
                    raise StartupError('feml_layers: the extraction layer must come after '
                                       'the filter layer')
                layers = layers[:1]
            else:
                layers = [self.db.layer]
        except StartupError:
            raise
        except FmapVprError as exc:
            raise StartupError(f'method {p["method"]}: {exc}') from None
        missing = [x for x in layers if x not in self.db.layers]
        if missing:
            wanted = ' '.join(dict.fromkeys([*self.db.layers, *missing]))
            raise StartupError(f'method {p["method"]} calibrates layers {", ".join(layers)}, '
                               f'the reference database {p["reference_db"]} holds '
                               f'{", ".join(self.db.layers)}: build it with `fmap-vpr '
                               f'build-db --layers {wanted}`')
        return list(dict.fromkeys(layers))

    def _position_converter(self, by_index: bool) -> PositionConverter:
        """How positions reach the DB's frame; StartupError when they cannot."""
        p = self.params
        source, frame = p['position_source'], self.db.position_frame
        if by_index:
            frame = PositionFrame.route()
        if source == 'navsat':
            origin = p['navsat_origin']
            if origin is not None:
                if frame.is_geodetic:
                    self.get_logger().warning(
                        f'navsat_origin {origin} replaces the DB\'s own {frame.describe()}')
                lat, lon, alt = [*(float(v) for v in origin), 0.0][:3]
                frame = PositionFrame.enu(lat, lon, alt, frame_id=frame.frame_id)
            elif not frame.is_geodetic:
                raise StartupError(
                    f'position_source navsat: the reference positions of {p["reference_db"]} '
                    f'are in the {frame.describe()}, so GPS fixes cannot be placed in it. '
                    'Build the database from a bag or CSV with GPS (its frame is recorded), '
                    'or set navsat_origin [lat, lon] to the origin its positions were made '
                    'with')
        try:
            return PositionConverter(frame, source, p['require_pose_frame'])
        except FmapVprError as exc:
            raise StartupError(str(exc)) from None

    def _publish_saved_mask(self) -> bool:
        """Publish ``mask_file`` if it was calibrated against this DB; return True if so."""
        path = self.params['mask_file']
        if not path or not Path(path).is_file():
            return False
        try:
            mask = FeatureMask.load(path)
            if mask.database_fingerprint != self.db.fingerprint:
                raise FmapVprError(f'it was calibrated against database '
                                   f'{mask.database_fingerprint or "(not recorded)"}, this '
                                   f'one is {self.db.fingerprint}')
            if mask.extraction_layer:
                matching_database(self.db.for_layer(mask.layer), FeatureMask.all_maps(
                    mask.backbone, mask.layer, mask.num_maps))
            else:
                matching_database(self.db, mask)
        except FmapVprError as exc:
            self.get_logger().info(f'not reusing mask file {Path(path).resolve()}: {exc}')
            return False
        with self._lock:
            self.mask, self.collection.state = mask, CollectionState.DONE
            self._mask_source = f'file {path}'
        self._mask_pub.publish(mask_to_msg(mask))
        self.get_logger().info(f'published the saved mask {mask.label} ({mask.kept.size}/'
                               f'{mask.num_maps} maps) from {Path(path).resolve()}; call '
                               '~/recalibrate to calibrate anew')
        return True

    # ----------------------------------------------------------------- collection
    def start_collection(self) -> None:
        """Forget the current collection and start a new one."""
        with self._lock:
            self.collection.start(time.monotonic())
        p = self.params
        self.get_logger().info(f'collecting {p["num_pairs"]} calibration pairs (stride '
                               f'{p["stride"]}, after {p["skip_frames"]} frames)')

    def _on_recalibrate(self, request: Trigger.Request,
                        response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            busy = self.collection.state is CollectionState.CALIBRATING
        self.start_collection()
        response.success = True
        response.message = (f'collecting {self.params["num_pairs"]} pairs'
                            + (' (the running calibration is discarded)' if busy else ''))
        return response

    def _on_image(self, msg: Image | CompressedImage) -> None:
        with self._lock:
            self._camera_frame = msg.header.frame_id
            self._enqueue(self.collection.add_image(stamp_to_sec(msg.header.stamp), msg,
                                                    time.monotonic()))

    def _on_position(self, msg: Any) -> None:
        try:
            position = self._converter(msg)
        except FmapVprError as exc:
            with self._lock:
                self.collection.reject_position(str(exc))
            self.get_logger().warning(f'position ignored: {exc}', throttle_duration_sec=5.0)
            return
        with self._lock:
            warn_frame = bool(self._converter.other_frames) and not self._warned_frame
            self._warned_frame = self._warned_frame or warn_frame
            self._enqueue(self.collection.add_position(stamp_to_sec(msg.header.stamp),
                                                       position))
        if warn_frame:
            self.get_logger().warning(
                f'poses in frame {next(iter(self._converter.other_frames))!r}, the DB in '
                f'{self.db.frame_id!r}: used as they are (require_pose_frame false)')

    def _enqueue(self, pairs: Iterable[Pair]) -> None:
        # Called with the lock held.
        for pair in pairs:
            if self._jobs.qsize() >= MAX_PENDING_FRAMES:  # describing lags far behind
                self.collection.counts.dropped_frames += 1
                continue
            self._jobs.put((self.collection.generation, pair))

    # ----------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            generation, pair = job
            with self._lock:
                if not self.collection.current(generation):
                    continue
            try:
                pairs = self._add_pair(generation, pair)
            except Exception as exc:  # noqa: BLE001 - a fault must not end the worker
                self._failure('describing a calibration frame', exc)
                continue
            if pairs is not None:
                try:
                    self._calibrate(generation, pairs)
                except Exception as exc:  # noqa: BLE001 - the node keeps serving
                    with self._lock:
                        self.collection.failed(generation)
                    self._failure('calibrating', exc)

    def _failure(self, doing: str, exc: Exception) -> None:
        """Log a fault with where it happened; it shows as ERROR on /diagnostics."""
        where = traceback.extract_tb(exc.__traceback__)[-1:]
        text = (f'{type(exc).__name__} while {doing}: {exc}'
                + (f' (at {where[0].filename}:{where[0].lineno})' if where else ''))
        with self._lock:
            self.collection.fault(text, time.monotonic())
        self.get_logger().error(f'{text}; the node keeps running (~/recalibrate to start '
                                'again)')

    def _add_pair(self, generation: int, pair: Pair) -> CalibrationPairs | None:
        """Describe one selected frame; return the calibration pairs once there are enough."""
        references = self.collection.references
        true_index, distance = references.nearest(pair.position)
        with self._lock:
            beyond = self.collection.beyond_tolerance(distance)
        if beyond:
            self.get_logger().warning(
                f'calibration frame at {pair.stamp:.3f} rejected: its nearest reference '
                f'({true_index}) is {distance:.1f} {references.units} away, beyond '
                f'pair_tolerance {self.params["pair_tolerance"]:g} {references.units}',
                throttle_duration_sec=2.0)
            return None
        try:
            rgb = image_message_to_rgb(pair.image, self._depth)
            local = None
            if self._layers == [self.extractor.layer]:
                one, local = self.extractor.describe_frame(rgb)
                pooled = {self.extractor.layer: one}
            else:
                pooled = {k: v[0] for k, v in
                          self.extractor.describe_layers([rgb], self._layers).items()}
        except FmapVprError as exc:
            with self._lock:
                self.collection.reject_image(str(exc))
            self.get_logger().warning(f'calibration frame rejected: {exc}',
                                      throttle_duration_sec=1.0)
            return None
        with self._lock:
            if not self.collection.collecting(generation):
                return None
            pairs = self.collection.add_pair(generation, pooled, true_index, pair.position,
                                             pair.stamp, time.monotonic(), local)
            n = len(self.collection.pooled)
        self.get_logger().info(f'calibration pair {n}/{self.params["num_pairs"]}: '
                               f'stamp {pair.stamp:.3f} -> reference {true_index} '
                               f'({distance:.1f} {references.units})')
        return pairs

    def _calibrate(self, generation: int, pairs: CalibrationPairs) -> None:
        p = self.params
        try:
            result = calibrate(pairs, self.db, self.settings)
        except FmapVprError as exc:
            with self._lock:
                self.collection.failed(generation, str(exc))
            self.get_logger().error(f'calibration failed: {exc}; call ~/recalibrate to retry')
            return
        with self._lock:
            done = self.collection.finish(generation, result, len(pairs))
            if done is None:
                return
            self.mask = mask = done.mask
            self._mask_source = f'calibration {done.number}'
        self._mask_pub.publish(mask_to_msg(mask))
        where = ''
        if p['mask_file']:
            try:
                mask.save(p['mask_file'])
                where = f', written to {p["mask_file"]}'
            except OSError as exc:
                self.get_logger().error(f'cannot write mask file {p["mask_file"]}: {exc}')
        self.get_logger().info(done.summary(where))

    # ----------------------------------------------------------------- diagnostics
    def status(self) -> dict[str, Any]:
        """Return the state, progress, counters and the stall reason ('' when none)."""
        c = self.collection
        with self._lock:
            values = dict(c.counts.as_dict(), state=c.state.value, pairs=len(c.pooled),
                          num_pairs=c.settings.num_pairs, selected_frames=c.selected,
                          pending_frames=c.sync.pending + self._jobs.qsize())
            values['stall'] = c.stall_reason(
                time.monotonic(), self._topic(self._image_sub), self._topic(self._pos_sub),
                POSITION_SOURCES[self.params['position_source']])
        return values

    @staticmethod
    def _topic(subscription: Any) -> str:
        return '(not subscribed)' if subscription is None else subscription.topic_name

    def _publish_diagnostics(self) -> None:
        level, message, values = self.diagnostic_status()
        status = diag.make_status(diag.status_name(self, 'calibration'), self._camera_frame,
                                  level, message, values)
        self._diag_pub.publish(diag.make_array(self.get_clock().now().to_msg(), status))

    def diagnostic_status(self) -> tuple[int, str, dict[str, Any]]:
        """Return (level, message, values) of the node's state now (also for tests)."""
        values = self.status()
        c = self.collection
        with self._lock:
            mask, error, source = self.mask, c.last_error, self._mask_source
            failure, failed_at = c.last_failure, c.last_failure_time
            values['last_position_error'] = c.last_position_error
        values['mask'] = ('none' if mask is None
                          else f'{mask.label} {mask.kept.size}/{mask.num_maps} maps')
        values['mask_fingerprint'] = '' if mask is None else mask.fingerprint
        values['mask_source'] = source
        values['database_fingerprint'] = self.db.fingerprint
        values['method'] = self.params['method']
        values['last_error'] = error
        values['last_failure'] = failure
        stall = values['stall']
        recent_failure = (failed_at is not None
                          and time.monotonic() - failed_at < diag.RATE_WINDOW_S)
        level = (diag.ERROR if values['state'] == 'failed' or recent_failure
                 else diag.WARN if stall else diag.OK)
        message = (f'{values["state"]}: {values["pairs"]}/{values["num_pairs"]} pairs'
                   if values['state'] in ('collecting', 'calibrating') else values['state'])
        if stall:
            message = f'stalled at {values["pairs"]}/{values["num_pairs"]} pairs: {stall}'
            self.get_logger().warning(message, throttle_duration_sec=STALL_LOG_PERIOD_S)
        if recent_failure or values['state'] == 'failed':
            message += f'; {failure or error}'
        return level, message, values


class CalibrationNode(CalibrationLogic, PlainNode):
    """Online feature-map-filtering calibration against a reference database.

    Keyword arguments go to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``,
    ``cli_args``, ``namespace``, ...). Raises :class:`~fmap_vpr.errors.StartupError` when
    the settings cannot be used (database, mask file, parameters).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters, configure and activate (see :class:`PlainNode`)."""
        super().__init__(node_name, **kwargs)


class ManagedCalibrationNode(CalibrationLogic, ManagedNode):
    """The same as a lifecycle (managed) node (see :class:`ManagedNode`)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters; configure/activate come as lifecycle transitions."""
        super().__init__(node_name, **kwargs)


def main(args: list[str] | None = None) -> int:
    """Console script ``calibration_node [--managed]`` (``ros2 run fmap_vpr ...``)."""
    return run_node(CalibrationNode, NODE_NAME, args, managed=ManagedCalibrationNode)


if __name__ == '__main__':
    raise SystemExit(main())
