"""recognition_node: camera images in, place hypotheses out.

Frames are never queued: the image callback hands the newest one to a worker thread
(:class:`~fmap_vpr.ros.worker.NewestItemWorker`) that describes and matches it and publishes
``place_match``, ``~/candidates`` and ``place_pose`` (and, while watched, ``~/match_image``:
:mod:`fmap_vpr.ros.match_image`). A new mask, or a live parameter
change, is prepared on a second worker (:class:`~fmap_vpr.ros.recognizers.RecognizerSlots`)
while matching goes on with the previous one. Topics, parameters and diagnostics are in
docs/ros_nodes.md.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from sensor_msgs.msg import CompressedImage, Image, PointCloud2
from std_msgs.msg import Header, UInt8MultiArray

from fmap_vpr.acceptance import RULE_SEQUENCE, RULE_SINGLE
from fmap_vpr.ambiguity import Ambiguity, assess
from fmap_vpr.database import QuerySizeCheck, ReferenceDatabase
from fmap_vpr.decisions import DecisionSettings
from fmap_vpr.errors import FmapVprError, StartupError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.image_messages import BitDepth, image_message_to_rgb
from fmap_vpr.index import index_directory
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer, Recognition, mask_acceptance
from fmap_vpr.positions import ROUTE_FRAME, metric_positions
from fmap_vpr.rerank import RerankSettings, mask_rerank
from fmap_vpr.ros import diagnostics as diag
from fmap_vpr.ros.images import subscribe_images
from fmap_vpr.ros.lifecycle import ManagedNode, NodeLogic, PlainNode
from fmap_vpr.ros.mask_msg import msg_to_mask
from fmap_vpr.ros.match_image import MatchImagePublisher
from fmap_vpr.ros.nav_outputs import NavOutputs
from fmap_vpr.ros.node_parameters import RECOGNITION
from fmap_vpr.ros.parameters import NodeParameters
from fmap_vpr.ros.place_match import encode_place_match
from fmap_vpr.ros.place_messages import candidates_pose_array
from fmap_vpr.ros.prior import PriorInput
from fmap_vpr.ros.qos import MASK_QOS, OUTPUT_QOS
from fmap_vpr.ros.recognition_status import (
    DecidedBy,
    RecognitionSnapshot,
    mask_label,
    recognition_status,
)
from fmap_vpr.ros.recognizers import (
    BoundedCache,
    FemlReferences,
    MaskRequest,
    PreparedRecognizer,
    RecognizerSlots,
)
from fmap_vpr.ros.startup import (
    load_database_and_extractor,
    load_torch_after_start,
    make_query_extractor,
    run_node,
)
from fmap_vpr.ros.sync import stamp_to_sec
from fmap_vpr.ros.worker import NewestItemWorker
from fmap_vpr.sequence import RESET_REASONS, SequenceParams

NODE_NAME = 'recognition_node'
#: Query extractors kept (one per layer and set of zeroed maps, least recently used go).
MAX_EXTRACTORS = 3
#: Filter Early, Match Late reference databases kept in memory, and as feml-*.npz files in
#: the cache folder (the oldest files are deleted).
MAX_FEML_DATABASES = 2
MAX_FEML_CACHE_FILES = 4
#: Seconds cleanup waits for each worker to finish the item in hand.
WORKER_STOP_TIMEOUT_S = 10.0
ALL_MAPS = 'all maps (no mask yet)'
#: What tells query extractors apart: the layer, the zeroed (layer, maps) or None, the
#: local layer ('' for none).
ExtractorKey = tuple[str, tuple[str, tuple[int, ...]] | None, str]


def extractor_key(db: ReferenceDatabase, local_layer: str = '') -> ExtractorKey:
    """Return what tells query extractors apart: the layer, the zeroed maps, the local layer."""
    zeroed = db.metadata.get('zeroed')
    return (db.layer, None if not zeroed else (zeroed['layer'], tuple(zeroed['maps'])),
            local_layer)


class RecognitionLogic(NodeLogic):
    """The recognition node's ROS wiring, shared by the plain and the managed node."""

    # ----------------------------------------------------------------- parameters
    def _declare(self) -> None:
        params = self.params = NodeParameters(self)
        params.declare_all(RECOGNITION)
        self._sequence_params = self._make_sequence_params()
        self._image_sub: Any = None
        self._mask_sub: Any = None
        self._slots = RecognizerSlots()
        params.on_change(self._on_live_change)

    def _make_sequence_params(self) -> SequenceParams | None:
        try:
            return SequenceParams.from_parameters(self.params.values)
        except FmapVprError as exc:
            raise StartupError(f'sequence parameters: {exc}') from None

    # ----------------------------------------------------------------- lifecycle steps
    def _configure(self) -> None:
        """Load the database, the network and the initial mask; create publishers."""
        p = self.params
        loaded = load_database_and_extractor(
            self, p['reference_db'], p['backbone'], p['layer'], p['weights'], p['crop'],
            p['num_threads'], p['runtime'], p['pooling'], p['rerank'], p['index'])
        self.db, self.extractor, self._threads = loaded.db, loaded.extractor, loaded.threads
        self._rerank = loaded.rerank
        self._lock = threading.Lock()
        self._depth = BitDepth(p['bit_depth'])
        self._sizes = QuerySizeCheck(self.db)
        self._extractors: BoundedCache[ExtractorKey, FeatureExtractor] = BoundedCache(
            MAX_EXTRACTORS)
        self._extractors.get(extractor_key(self.db, self.extractor.local_layer),
                             lambda: loaded.extractor)
        log = self.get_logger()
        self._feml = FemlReferences(
            self.db, lambda template: make_query_extractor(
                template, p['weights'], p['runtime'], self._threads, batch_size=16, check=False),
            p['redescribe_references'], log=log.info, warn=log.warning,
            progress=self._describing, memory=BoundedCache(MAX_FEML_DATABASES),
            max_files=MAX_FEML_CACHE_FILES)
        self._slots = RecognizerSlots()
        self._preparing = ''
        self._preparing_since = 0.0
        self._counts = dict(waiting_for_mask=0, masks_received=0, masks_decode_rejected=0,
                            ambiguous_accepted=0, poses_withheld=0)
        self._ambiguity: Ambiguity | None = None  # of the last accepted frame
        self._resets = dict.fromkeys(RESET_REASONS, 0)
        self._latency = diag.LatencyStats()
        self._rates = diag.RateWindow()
        self._camera_frame = ''
        self._last_stamp_age = float('nan')
        self._last_sequence: Any = None
        self._decided = DecidedBy()
        self._prior = PriorInput(self, self.db, p.values)
        self._nav = NavOutputs(self, self.db, p)  # checks the geometry parameters
        self._masks = NewestItemWorker(self._prepare_mask, 'fmap_vpr_mask',
                                       self._mask_problem)
        self._frames = NewestItemWorker(self._process_frame, 'fmap_vpr_recognition',
                                        self._frame_problem)
        try:
            self._load_initial_mask(p['mask_file'], p['wait_for_mask'])
        except FmapVprError:
            self._stop_workers()
            raise
        self._match_pub = self._publisher(PointCloud2, 'place_match', OUTPUT_QOS)
        self._candidates_pub = self._publisher(PoseArray, '~/candidates', OUTPUT_QOS)
        self._nav.open(self._publisher)
        self._match_image = MatchImagePublisher(self, self.db, self._publisher)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._diag_timer = self.create_timer(p['diagnostics_period'], self._publish_diagnostics)
        self._configured = True
        if metric_positions(self.db):
            self.get_logger().info(f'positions in {self.db.frame_id!r} are published as '
                                   f'{p["map_frame"]!r}')

    def _activate(self) -> None:
        """Subscribe to images and masks."""
        p = self.params
        self._image_sub = subscribe_images(self, p['image_type'], p['compressed_suffix'],
                                           self._on_image)
        self._mask_sub = self.create_subscription(UInt8MultiArray, 'feature_mask',
                                                  self._on_mask, MASK_QOS)
        self._prior.subscribe()
        seq = self._sequence_params
        self.get_logger().info(
            f'ready: {p["image_type"]} images on {self._image_sub.topic_name}, top '
            f'{p["top_k"]} on {self._match_pub.topic_name}, window {p["window"]}, threshold '
            f'{p["threshold"]}, '
            f'{"single frames" if seq is None else f"sequences of {seq.length} frames"}, '
            f'mask {self._mask_label()}')
        load_torch_after_start(self, self._threads)

    def _deactivate(self) -> None:
        """Unsubscribe (no more input, so nothing is published)."""
        for sub in (self._image_sub, self._mask_sub):
            if sub is not None:
                self.destroy_subscription(sub)
        self._image_sub = self._mask_sub = None
        self._prior.unsubscribe()  # made in configure, as everything deactivate undoes

    def _cleanup(self) -> None:
        """Stop the workers; destroy the timer and the publishers; free DB and networks."""
        self._deactivate()
        self._stop_workers()
        self.destroy_timer(self._diag_timer)
        self._match_image.stop()
        self._nav.destroy()
        for pub in (self._match_pub, self._candidates_pub, *self._nav.publishers,
                    self._match_image.publisher):
            self._destroy_publisher(pub)
        self.destroy_publisher(self._diag_pub)
        self._extractors.clear()
        self._feml.clear()
        self._configured = False

    def _stop_workers(self) -> None:
        # Closed first: a worker still busy after the timeout can no longer hand anything in.
        self._slots.close()
        for worker in (self._frames, self._masks):
            worker.stop(WORKER_STOP_TIMEOUT_S)

    # ----------------------------------------------------------------- masks
    def _load_initial_mask(self, mask_file: str, wait_for_mask: bool) -> None:
        mask = None
        if mask_file:
            try:
                mask = FeatureMask.load(mask_file)
            except FmapVprError as exc:
                if Path(mask_file).exists():
                    raise StartupError(str(exc)) from None
                until = ('skipping frames' if wait_for_mask else 'matching with all maps')
                self.get_logger().warning(f'mask file {Path(mask_file).resolve()} does not '
                                          f'exist (yet): {until} until a mask arrives on '
                                          'feature_mask')
        if mask is not None and not self._feml.needed(mask):
            try:
                self._slots.set_active(self._prepare(MaskRequest(f'file {mask_file}', mask)))
            except FmapVprError as exc:
                raise StartupError(f'mask file {mask_file}: {exc}') from None
            return
        if not wait_for_mask:
            self._slots.set_active(self._prepare(MaskRequest(ALL_MAPS, None)))
        if mask is not None:
            # Describing the references takes minutes: on the mask worker, not in configure.
            self.get_logger().info(f'mask file {mask_file}: the references are described '
                                   'again in the background (progress on /diagnostics)')
            self._submit(MaskRequest(f'file {mask_file}', mask))

    def _prepare(self, request: MaskRequest) -> PreparedRecognizer:
        """Build the recognizer (and extractor) of ``request`` with the current parameters."""
        mask = request.mask
        self._preparing = f'mask {mask.label}' if mask is not None else 'all maps'
        self._preparing_since = time.monotonic()
        try:
            recognizer = self._build_recognizer(mask)
            extractor = self._extractor_for(recognizer.db, recognizer.rerank)
        finally:
            self._preparing = ''
        return PreparedRecognizer(recognizer, extractor, request)

    def _build_recognizer(self, mask: FeatureMask | None) -> PlaceRecognizer:
        """Return a recognizer for ``mask``; for FEML, describe the references if needed."""
        p = self.params
        rerank, off = mask_rerank(p['rerank'], self._rerank,
                                  mask is not None and bool(mask.extraction_layer))
        if off:
            self.get_logger().info(off, once=True)
        kwargs: dict[str, Any] = dict(mask=mask, top_k=p['top_k'], threshold=p['threshold'],
                                      distinct_m=p['distinct_m'],
                                      store=p['reference_store'],
                                      sequence=self._sequence_params, index=p['index'],
                                      log=self.get_logger().info,
                                      index_dir=(p['index_dir']
                                                 or index_directory(p['reference_db'])),
                                      decision=self._decision(mask), rerank=rerank)
        return self._feml.recognizer(mask, lambda db: PlaceRecognizer(db, p['window'], **kwargs))

    def _decision(self, mask: FeatureMask | None) -> DecisionSettings:
        """Return the accept rule: the given threshold, else the mask's calibrated one."""
        rule = RULE_SINGLE if self._sequence_params is None else RULE_SEQUENCE
        return DecisionSettings.resolve(rule, mask_acceptance(mask),
                                        self.params['threshold'] or None)

    def _describing(self, what: str) -> None:
        self._preparing = what  # shown on /diagnostics while the references are described

    def _extractor_for(self, db: ReferenceDatabase, rerank: RerankSettings | None
                       ) -> FeatureExtractor:
        """Return (building once) the extractor that describes queries as ``db`` does."""
        p = self.params
        local = rerank.layer if rerank else ''
        return self._extractors.get(extractor_key(db, local), lambda: make_query_extractor(
            db, p['weights'], p['runtime'], self._threads, local_layer=local))

    def _submit(self, request: MaskRequest) -> None:
        self._slots.request(request)
        self._masks.submit(request)

    def _on_mask(self, msg: UInt8MultiArray) -> None:
        try:
            mask = msg_to_mask(msg)
        except FmapVprError as exc:
            with self._lock:
                self._counts['masks_decode_rejected'] += 1
            self._mask_problem('rejected', str(exc))
            return
        self._submit(MaskRequest('topic feature_mask', mask))

    def _prepare_mask(self, request: MaskRequest, received: float) -> bool:
        """Prepare the recognizer of a new mask or new parameters (mask worker)."""
        try:
            prepared = self._prepare(request)
        except Exception:
            self._slots.refused(request)
            raise
        if not self._slots.offer(prepared):
            return False  # cleaned up meanwhile
        mask = request.mask
        if request.source.startswith('topic'):
            with self._lock:
                self._counts['masks_received'] += 1
        if mask is not None:
            self.get_logger().info(
                f'new feature mask {mask.label} ({request.source}): {mask.kept.size}/'
                f'{mask.num_maps} maps kept, matching at {prepared.recognizer.layer}, used '
                'from the next frame')
        return True

    def _mask_problem(self, kind: str, message: str) -> None:
        self.get_logger().error(f'{kind} feature mask: {message}; keeping mask '
                                f'{self._mask_label()}')

    # ----------------------------------------------------------------- live parameters
    def _on_live_change(self, changed: dict[str, Any]) -> None:
        if not self._configured:  # used when it is configured
            return
        for entry in self._slots.entries():
            entry.recognizer.top_k = self.params['top_k']
            entry.recognizer.threshold = self.params['threshold']
            entry.recognizer.decision = self._decision(entry.recognizer.mask)
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{k}={v}' for k, v in changed.items()))
        # The newest request, not the recognizer in use: a mask that arrived a moment
        # earlier and is still being prepared must not be replaced by the older one.
        requested = self._slots.requested
        if 'window' in changed and requested is not None:
            self._submit(MaskRequest('window changed', requested.mask))
        if 'wait_for_mask' in changed:
            if not changed['wait_for_mask'] and requested is None:
                self._submit(MaskRequest(ALL_MAPS, None))
            elif changed['wait_for_mask']:
                self._slots.drop_all_maps()

    # ----------------------------------------------------------------- frames
    def _on_image(self, msg: Image | CompressedImage) -> None:
        self._frames.submit(msg)

    def _frame_problem(self, kind: str, message: str) -> None:
        log, text = self.get_logger(), f'frame {kind}: {message}'
        if kind == 'failed':
            log.error(text, throttle_duration_sec=1.0)
        else:
            log.warning(text, throttle_duration_sec=1.0)

    def _process_frame(self, msg: Image | CompressedImage, received: float) -> bool:
        active = self._slots.take()
        stamp = stamp_to_sec(msg.header.stamp)
        with self._lock:
            self._camera_frame = msg.header.frame_id
            self._last_stamp_age = self.get_clock().now().nanoseconds * 1e-9 - stamp
            if active is None:
                self._counts['waiting_for_mask'] += 1
                return False
        recognizer = active.recognizer
        rgb = image_message_to_rgb(msg, self._depth)
        if self._sizes.update(rgb.shape[1], rgb.shape[0]):  # once per new size
            self.get_logger().warning(self._sizes.warning)
        pooled, local = active.extractor.describe_frame(rgb)
        result = recognizer.recognise_frame(pooled, stamp, self._prior.rows(stamp), local)
        if self._frames.stopping:
            return False
        self._publish(msg.header, recognizer, result)
        self._match_image.publish(msg.header, rgb, recognizer, result)  # after the answer
        with self._lock:
            self._latency.add(time.monotonic() - received)
            self._decided.add(result)
            if result.sequence is not None:
                self._last_sequence = result.sequence
                if result.sequence.reset:
                    self._resets[result.sequence.reset] += 1
        return True

    # ----------------------------------------------------------------- publishing
    def _publish(self, header: Header, recognizer: PlaceRecognizer,
                 result: Recognition) -> None:
        candidates = result.candidates
        db = recognizer.db
        metric = metric_positions(db)
        frame = self.params['map_frame'] if metric else ROUTE_FRAME
        mask = recognizer.mask
        self._match_pub.publish(encode_place_match(
            header, candidates, frame, None if mask is None else mask.fingerprint))
        self._candidates_pub.publish(candidates_pose_array(header, candidates, frame,
                                                           self._nav.yaws, self._nav.geometry))
        if not candidates[0].accepted:
            return
        threshold = (recognizer.threshold if recognizer.decision is None
                     else recognizer.decision.threshold)
        ambiguity = assess(candidates, self.params['rival_score'])
        withhold = ambiguity.ambiguous and self.params['ambiguous_pose'] == 'withhold'
        with self._lock:
            self._ambiguity = ambiguity
            self._counts['ambiguous_accepted'] += ambiguity.ambiguous
            self._counts['poses_withheld'] += self._nav.metric and withhold
        if not withhold:
            self._nav.publish(header, candidates, threshold, self.params['position_sigma'],
                              self.params['yaw_sigma'], self.params['rival_score'])

    # ----------------------------------------------------------------- diagnostics
    def _mask_label(self) -> str:
        return mask_label(self._slots.active)

    @property
    def prepared(self) -> bool:
        """Return True when no mask or parameter change is still being prepared."""
        return self._masks.idle

    @property
    def recognizer(self) -> PlaceRecognizer | None:
        """Return the recognizer in use (None while waiting for a mask)."""
        active = self._slots.active
        return None if active is None else active.recognizer

    @property
    def next_recognizer(self) -> PlaceRecognizer | None:
        """Return the recognizer the next frame is matched with (None: it waits for a mask)."""
        entries = self._slots.entries()
        return entries[-1].recognizer if entries else None

    def counts(self) -> dict[str, int]:
        """Return a snapshot of the frame and mask counters."""
        frames, masks = self._frames.snapshot(), self._masks.snapshot()
        with self._lock:
            return dict(frames_in=frames['submitted'], processed=frames['processed'],
                        dropped=frames['dropped'], rejected=frames['rejected'],
                        failed=frames['failed'], waiting_for_mask=self._counts['waiting_for_mask'],
                        masks_received=self._counts['masks_received'],
                        masks_rejected=(masks['rejected'] + masks['failed']
                                        + self._counts['masks_decode_rejected']),
                        masks_superseded=masks['dropped'],
                        ambiguous_accepted=self._counts['ambiguous_accepted'],
                        poses_withheld=self._counts['poses_withheld'])

    def diagnostic_status(self) -> tuple[int, str, dict[str, Any]]:
        """Return (level, message, values) of the node's state now (also for tests)."""
        counts = self.counts()
        self._rates.sample(counts)
        preparing = self._preparing
        if preparing:
            preparing += f' ({time.monotonic() - self._preparing_since:.0f} s so far)'
        problem_time = self._frames.last_problem_time
        with self._lock:
            snapshot = RecognitionSnapshot(
                counts=counts, rates=self._rates.rates(), window=self._rates.increase(),
                rate_span_s=self._rates.span_s, active=self._slots.active, db=self.db,
                reference_db=self.params['reference_db'],
                latency_mean_s=self._latency.mean, latency_p95_s=self._latency.p95,
                stamp_age_s=self._last_stamp_age, last_problem=self._frames.last_problem,
                problem_recent=(problem_time is not None
                                and time.monotonic() - problem_time < diag.RATE_WINDOW_S),
                preparing=preparing, size_values=self._sizes.values(),
                prior_values=self._prior.status(), sequence=self._sequence_params,
                last_sequence=self._last_sequence, resets=dict(self._resets),
                ambiguity=self._ambiguity, decided=self._decided.values())
        return recognition_status(snapshot)

    def _publish_diagnostics(self) -> None:
        level, message, values = self.diagnostic_status()
        status = diag.make_status(diag.status_name(self, 'place recognition'),
                                  self._camera_frame, level, message, values)
        self._diag_pub.publish(diag.make_array(self.get_clock().now().to_msg(), status))


class RecognitionNode(RecognitionLogic, PlainNode):
    """Match every (newest) camera frame against the reference database.

    Keyword arguments go to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``,
    ``cli_args``, ``namespace``, ...). Raises :class:`~fmap_vpr.errors.StartupError` when
    the settings cannot be used (database, mask file, parameters).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters, configure and activate (see :class:`PlainNode`)."""
        super().__init__(node_name, **kwargs)


class ManagedRecognitionNode(RecognitionLogic, ManagedNode):
    """The same as a lifecycle (managed) node (see :class:`ManagedNode`)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters; configure/activate come as lifecycle transitions."""
        super().__init__(node_name, **kwargs)


def main(args: list[str] | None = None) -> int:
    """Console script ``recognition_node [--managed]`` (``ros2 run fmap_vpr ...``)."""
    return run_node(RecognitionNode, NODE_NAME, args, managed=ManagedRecognitionNode)


if __name__ == '__main__':
    raise SystemExit(main())
