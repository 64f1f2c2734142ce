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
from fmap_vpr.database import QuerySizeCheck, ReferenceDatabase
from fmap_vpr.decisions import DecisionSettings
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError, StartupError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.image_messages import BitDepth, image_message_to_rgb
from fmap_vpr.index import KINDS, index_directory
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import STORES
from fmap_vpr.pipeline import PlaceRecognizer, Recognition, mask_acceptance, matching_database
from fmap_vpr.positions import ROUTE_FRAME
from fmap_vpr.ros import diagnostics as diag
from fmap_vpr.ros.images import subscribe_images
from fmap_vpr.ros.lifecycle import ManagedNode, NodeLogic, PlainNode
from fmap_vpr.ros.mask_msg import msg_to_mask
from fmap_vpr.ros.match_image import MatchImagePublisher
from fmap_vpr.ros.nav_outputs import NavOutputs, declare_nav_parameters, metric_positions
from fmap_vpr.ros.parameters import NodeParameters, declare_input_parameters
from fmap_vpr.ros.place_match import encode_place_match
from fmap_vpr.ros.place_messages import candidates_pose_array
from fmap_vpr.ros.prior import PriorInput, declare_prior_parameters
from fmap_vpr.ros.qos import MASK_QOS, OUTPUT_QOS
from fmap_vpr.ros.recognizers import (
    BoundedCache,
    MaskRequest,
    PreparedRecognizer,
    RecognizerSlots,
    prune_files,
)
from fmap_vpr.ros.startup import (
    load_database_and_extractor,
    load_torch_after_start,
    make_query_extractor,
    run_node,
)
from fmap_vpr.ros.sync import stamp_to_sec
from fmap_vpr.ros.worker import NewestItemWorker
from fmap_vpr.runtime import cache_dir
from fmap_vpr.sequence import RESET_REASONS, SequenceParams

NODE_NAME = 'recognition_node'
#: Default name of the frame of the reference positions (not ``map``: that is the robot's).
MAP_FRAME_DEFAULT = 'vpr_map'
#: Parameters that change at run time.
LIVE_PARAMETERS = ('threshold', 'top_k', 'window', 'position_sigma', 'wait_for_mask')
#: Query extractors kept (one per layer and set of zeroed maps, least recently used go).
MAX_EXTRACTORS = 3
#: Filter Early, Match Late reference databases kept in memory, and as feml-*.npz files in
#: the cache folder (the oldest files are deleted).
MAX_FEML_DATABASES = 2
MAX_FEML_CACHE_FILES = 4
#: Seconds cleanup waits for each worker to finish the item in hand.
WORKER_STOP_TIMEOUT_S = 10.0
ALL_MAPS = 'all maps (no mask yet)'


def extractor_key(db: ReferenceDatabase) -> tuple:
    """Return what tells query extractors apart: the layer and the zeroed maps."""
    zeroed = db.metadata.get('zeroed')
    return db.layer, None if not zeroed else (zeroed['layer'], tuple(zeroed['maps']))


class RecognitionLogic(NodeLogic):
    """The recognition node's ROS wiring, shared by the plain and the managed node."""

    # ----------------------------------------------------------------- parameters
    def _declare(self) -> None:
        params = self.params = NodeParameters(self)
        declare_input_parameters(params)
        declare_prior_parameters(params)
        d = params.declare
        d('mask_file', '', 'Mask file (YAML/JSON) to start from; empty = none. Relative '
          'paths are relative to the working directory of the node process')
        d('wait_for_mask', False, 'Until a mask arrives: true = skip frames, false = match '
          'with all maps', live=True)
        d('window', 20, 'Rwindow: references within +-window of the best are not '
          'competitors in the quality ratio', live=True, minimum=0)
        d('top_k', 5, 'Candidates published per frame', live=True, minimum=1)
        d('reference_store', 'float32', 'How the matcher keeps the references: float32, or '
          'float16 (half the memory)', choices=STORES)
        d('index', 'auto', 'How a frame finds its place: exact (scan every reference), ivf '
          '(approximate index, its shortlist re-ranked exactly), auto (exact while the map '
          'is small, ivf above)', choices=KINDS)
        d('index_dir', '', 'Folder of the stored indexes (built once per mask, then loaded); '
          'empty = REFERENCE_DB.index beside the database')
        d('threshold', 0.0, 'Accept a match when quality <= threshold; 0 = the threshold '
          'the calibration chose for its target precision (recorded in the mask; no mask '
          'with one: nothing is accepted)', live=True, minimum=0.0)
        d('position_sigma', 10.0, 'place_pose 1-sigma position error (m) of a correct match '
          '(grows with the candidates\' spread and the quality)', live=True, minimum=0.0,
          positive=True)
        d('yaw_sigma', 0.3, 'place_pose 1-sigma yaw error (rad) where headings are known',
          minimum=0.0, positive=True)
        d('map_frame', MAP_FRAME_DEFAULT, 'Frame id of place_match, ~/candidates and '
          'place_pose when the database has positions (a frame of its own, not the robot\'s '
          'map: publish a static transform map -> map_frame)')
        d('camera_offset', 'float[]', '[x, y, yaw] of the camera in base_link; it moves '
          'place_pose only where it differs from the reference robot\'s camera '
          '(reference_camera_offset); unset = the same rig', length=(3,))
        declare_nav_parameters(params)
        d('diagnostics_period', 1.0, 'Seconds between /diagnostics messages', minimum=0.01)
        defaults = SequenceParams()
        d('sequence_length', defaults.length, 'Frames matched as one sequence (SeqSLAM-'
          'style; the decision rule: accept on the sequence, single frames while it warms '
          'up); 0 = the single-frame rule', minimum=0)
        d('sequence_v_min', defaults.v_min, 'Slowest velocity, references per frame',
          minimum=0.0)
        d('sequence_v_max', defaults.v_max, 'Fastest velocity, references per frame',
          minimum=0.0)
        d('sequence_v_step', 0.0, 'Velocity grid step; 0 = the distinct integer advances',
          minimum=0.0)
        d('contrast_window', defaults.contrast_window, 'Local contrast normalisation over '
          'references j +- R/2; 0 = off', minimum=0)
        d('sequence_frame_period', 0.0, 'Seconds per frame; 0 = the median stamp difference',
          minimum=0.0)
        d('sequence_max_gap_frames', 0.0, 'A stamp gap longer than this many frame periods '
          'restarts the sequence; 0 = sequence_length', minimum=0.0)
        d('sequence_reset_quality', 0.0, 'Restart the sequence when the best quality stays '
          'above this (the robot left the route); 0 = never', minimum=0.0)
        d('sequence_reset_frames', 0, '... for this many frames; 0 = sequence_length',
          minimum=0)
        d('redescribe_references', True, 'For a Filter Early, Match Late mask the database '
          'cannot serve: describe the references again from the source the database records '
          '(cached under $FMAP_VPR_CACHE_DIR)')
        self._sequence_params = self._make_sequence_params()
        self._image_sub: Any = None
        self._mask_sub: Any = None
        self._slots = RecognizerSlots()
        params.on_change(self._on_live_change)

    def _make_sequence_params(self) -> SequenceParams | None:
        p = self.params
        if p['sequence_length'] == 0:
            return None
        try:
            return SequenceParams(
                length=p['sequence_length'], v_min=p['sequence_v_min'],
                v_max=p['sequence_v_max'], v_step=p['sequence_v_step'] or None,
                contrast_window=p['contrast_window'],
                frame_period=p['sequence_frame_period'] or None,
                max_gap_frames=p['sequence_max_gap_frames'] or None,
                reset_quality=p['sequence_reset_quality'] or None,
                reset_frames=p['sequence_reset_frames'] or None)
        except FmapVprError as exc:
            raise StartupError(f'sequence parameters: {exc}') from None

    # ----------------------------------------------------------------- lifecycle steps
    def _configure(self) -> None:
        """Load the database, the network and the initial mask; create publishers."""
        p = self.params
        loaded = load_database_and_extractor(
            self, p['reference_db'], p['backbone'], p['layer'], p['weights'], p['crop'],
            p['num_threads'], p['runtime'], p['pooling'])
        self.db, self.extractor, self._threads = loaded.db, loaded.extractor, loaded.threads
        self._lock = threading.Lock()
        self._depth = BitDepth(p['bit_depth'])
        self._sizes = QuerySizeCheck(self.db)
        self._extractors: BoundedCache[tuple, FeatureExtractor] = BoundedCache(MAX_EXTRACTORS)
        self._extractors.get(extractor_key(self.db), lambda: loaded.extractor)
        self._feml_dbs: BoundedCache[str, ReferenceDatabase] = BoundedCache(MAX_FEML_DATABASES)
        self._slots = RecognizerSlots()
        self._preparing = ''
        self._preparing_since = 0.0
        self._counts = dict(waiting_for_mask=0, masks_received=0, masks_decode_rejected=0)
        self._resets = dict.fromkeys(RESET_REASONS, 0)
        self._latency = diag.LatencyStats()
        self._rates = diag.RateWindow()
        self._camera_frame = ''
        self._last_stamp_age = float('nan')
        self._last_sequence: Any = None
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
        self._feml_dbs.clear()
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
        if mask is not None and not self._needs_redescription(mask):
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

    def _needs_redescription(self, mask: FeatureMask) -> bool:
        """Return True for a Filter Early, Match Late mask whose references must be described."""
        if not mask.extraction_layer or not self.params['redescribe_references']:
            return False
        if mask.database_fingerprint and mask.database_fingerprint != self.db.fingerprint:
            return False  # refused at once, by the recognizer
        try:
            matching_database(self.db, mask)
        except DatabaseMismatchError:
            return True
        return False

    def _prepare(self, request: MaskRequest) -> PreparedRecognizer:
        """Build the recognizer (and extractor) of ``request`` with the current parameters."""
        mask = request.mask
        self._preparing = f'mask {mask.label}' if mask is not None else 'all maps'
        self._preparing_since = time.monotonic()
        try:
            recognizer = self._build_recognizer(mask)
            extractor = self._extractor_for(recognizer.db)
        finally:
            self._preparing = ''
        return PreparedRecognizer(recognizer, extractor, request)

    def _build_recognizer(self, mask: FeatureMask | None) -> PlaceRecognizer:
        """Return a recognizer for ``mask``; for FEML, describe the references if needed."""
        p = self.params
        kwargs: dict[str, Any] = dict(mask=mask, top_k=p['top_k'], threshold=p['threshold'],
                                      store=p['reference_store'],
                                      sequence=self._sequence_params, index=p['index'],
                                      log=self.get_logger().info,
                                      index_dir=(p['index_dir']
                                                 or index_directory(p['reference_db'])),
                                      decision=self._decision(mask))
        try:
            return PlaceRecognizer(self.db, p['window'], **kwargs)
        except DatabaseMismatchError:
            if mask is None or not mask.extraction_layer or not p['redescribe_references']:
                raise
        key = f'{self.db.fingerprint}-{mask.fingerprint}'
        db = self._feml_dbs.get(key, lambda: self._feml_database(key, mask))
        return PlaceRecognizer(db, p['window'], **kwargs)

    def _decision(self, mask: FeatureMask | None) -> DecisionSettings:
        """Return the accept rule: the given threshold, else the mask's calibrated one."""
        rule = RULE_SINGLE if self._sequence_params is None else RULE_SEQUENCE
        return DecisionSettings.resolve(rule, mask_acceptance(mask),
                                        self.params['threshold'] or None)

    def _feml_database(self, key: str, mask: FeatureMask) -> ReferenceDatabase:
        """Return the references described by the mask's zeroed network (cached on disk)."""
        folder = cache_dir()
        path = folder / f'feml-{key}.npz'
        if path.is_file():
            try:
                db = ReferenceDatabase.load(path)
                path.touch()  # used now: pruned last
                self.get_logger().info(f'Filter Early, Match Late references from {path}')
                return db
            except FmapVprError as exc:
                self.get_logger().warning(f'ignoring cached {path}: {exc}')
        zeroed = mask.zeroed_maps()
        template = ReferenceDatabase(
            self.db.descriptors, dict(self.db.metadata, layer=mask.extraction_layer,
                                      zeroed={'layer': zeroed[0], 'maps': zeroed[1]}))
        p = self.params
        extractor = make_query_extractor(template, p['weights'], p['runtime'], self._threads,
                                         batch_size=16, check=False)
        t0 = time.monotonic()
        what = (f'describing {len(self.db)} references with {len(zeroed[1])} maps of '
                f'{zeroed[0]} zeroed (mask {mask.label})')
        self._preparing = what
        self.get_logger().info(f'Filter Early, Match Late: {what}')
        # Imported here: the bag readers (rosbags, mcap) cost every start 0.35 s, and only
        # a Filter Early, Match Late mask needs them.
        from fmap_vpr.bags.describe import redescribe_database
        db = redescribe_database(self.db, extractor)
        self.get_logger().info(f'described the references in {time.monotonic() - t0:.1f} s; '
                               f'cached as {path}')
        try:
            db.save(path)
            prune_files(folder, 'feml-*.npz', MAX_FEML_CACHE_FILES)
        except OSError as exc:
            self.get_logger().warning(f'cannot cache {path}: {exc}')
        return db

    def _extractor_for(self, db: ReferenceDatabase) -> FeatureExtractor:
        """Return (building once) the extractor that describes queries as ``db`` does."""
        p = self.params
        return self._extractors.get(extractor_key(db), lambda: make_query_extractor(
            db, p['weights'], p['runtime'], self._threads))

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
        log = self.get_logger()
        (log.error if kind == 'failed' else log.warning)(
            f'frame {kind}: {message}', throttle_duration_sec=1.0)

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
        pooled = active.extractor.describe_one(rgb)
        result = recognizer.recognise_frame(pooled, stamp, self._prior.rows(stamp))
        if self._frames.stopping:
            return False
        self._publish(msg.header, recognizer, result)
        self._match_image.publish(msg.header, rgb, recognizer, result)  # after the answer
        with self._lock:
            self._latency.add(time.monotonic() - received)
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
                                                           self._nav.yaws))
        threshold = (recognizer.threshold if recognizer.decision is None
                     else recognizer.decision.threshold)
        self._nav.publish(header, candidates, threshold, self.params['position_sigma'],
                          self.params['yaw_sigma'])

    # ----------------------------------------------------------------- diagnostics
    def _mask_label(self) -> str:
        active = self._slots.active
        if active is None:
            return 'none (waiting for feature_mask)'
        r = active.recognizer
        if r.mask is None:
            return f'all {r.db.num_maps} maps of {r.layer}'
        return f'{r.mask.label} {r.mask.kept.size}/{r.mask.num_maps} maps'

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

    def counts(self) -> dict:
        """Return a snapshot of the frame and mask counters."""
        frames, masks = self._frames.snapshot(), self._masks.snapshot()
        with self._lock:
            return dict(frames_in=frames['submitted'], processed=frames['processed'],
                        dropped=frames['dropped'], rejected=frames['rejected'],
                        failed=frames['failed'], waiting_for_mask=self._counts['waiting_for_mask'],
                        masks_received=self._counts['masks_received'],
                        masks_rejected=(masks['rejected'] + masks['failed']
                                        + self._counts['masks_decode_rejected']),
                        masks_superseded=masks['dropped'])

    def diagnostic_status(self) -> tuple[int, str, dict]:
        """Return (level, message, values) of the node's state now (also for tests)."""
        counts = self.counts()
        self._rates.sample(counts)
        rates, window = self._rates.rates(), self._rates.increase()
        active = self._slots.active
        with self._lock:
            mean, p95 = self._latency.mean, self._latency.p95
            seq, age = self._last_sequence, self._last_stamp_age
        mask = self._mask_label()
        problem = self._frames.last_problem
        recent = (self._frames.last_problem_time is not None
                  and time.monotonic() - self._frames.last_problem_time < diag.RATE_WINDOW_S)
        frames_window = window.get('frames_in', 0.0)
        drop_fraction = (window.get('dropped', 0.0) / frames_window if frames_window
                         else 0.0)
        level, message = diag.OK, 'matching'
        if window.get('failed', 0.0) > 0:
            level, message = diag.ERROR, f'processing failed: {problem}'
        elif active is None:
            level, message = diag.WARN, 'waiting for a feature mask'
        elif drop_fraction > 0.5:
            level, message = (diag.WARN, f'dropping {100 * drop_fraction:.0f}% of the frames '
                              '(processing slower than input)')
        elif window.get('rejected', 0.0) > 0 and recent:
            level, message = diag.WARN, f'rejecting frames: {problem}'
        elif counts['frames_in'] and frames_window == 0 and self._rates.span_s >= 2.0:
            level, message = diag.WARN, 'no images in the last ' \
                f'{self._rates.span_s:.0f} s'
        preparing = self._preparing
        if preparing:
            preparing += f' ({time.monotonic() - self._preparing_since:.0f} s so far)'
            message += f'; preparing {preparing}'
        values = dict(counts, input_rate_hz=rates.get('frames_in', float('nan')),
                      processed_rate_hz=rates.get('processed', float('nan')),
                      drop_fraction_window=drop_fraction,
                      rate_window_s=self._rates.span_s, stamp_age_ms=age * 1e3,
                      latency_mean_ms=mean * 1e3, latency_p95_ms=p95 * 1e3, mask=mask,
                      mask_fingerprint=('' if active is None or active.mask is None
                                        else active.mask.fingerprint),
                      mask_source='none' if active is None else active.request.source,
                      preparing=preparing, reference_db=self.params['reference_db'],
                      database_fingerprint=self.db.fingerprint, backbone=self.db.backbone,
                      layer=active.recognizer.layer if active is not None else self.db.layer,
                      references=len(self.db), last_error=problem, **self._sizes.values(),
                      **self._prior.status(),
                      index=active.recognizer.matcher.index_kind if active is not None else '')
        decision = None if active is None else active.recognizer.decision
        if decision is not None:
            values.update(decision_rule=decision.rule, threshold=decision.threshold,
                          threshold_source=decision.source)
            if decision.source == 'none':
                level = max(level, diag.WARN)
                message += ('; nothing is accepted: no calibrated acceptance threshold (no '
                            'mask, or a mask without one): calibrate, or set threshold')
        if self._sequence_params is not None:
            values.update(sequence_length=self._sequence_params.length,
                          sequence_frames_used=seq.frames_used if seq else 0,
                          sequence_warming_up=bool(seq.warming_up) if seq else True,
                          **{f'sequence_resets_{k}': v for k, v in self._resets.items()})
        return level, message, values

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
