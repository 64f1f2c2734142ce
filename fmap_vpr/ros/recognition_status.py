"""What the recognition node reports on ``/diagnostics``, from a snapshot of its state.

The node takes a :class:`RecognitionSnapshot` under its lock; :func:`recognition_status`
turns it into the level, message and values (docs/ros_nodes.md lists them) without rclpy
state, so the rules can be read and tested in one place.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from fmap_vpr.acceptance import RULE_SEQUENCE
from fmap_vpr.ambiguity import Ambiguity
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import BY_ON_TRACK, BY_SEQUENCE, BY_SINGLE
from fmap_vpr.pipeline import Recognition
from fmap_vpr.ros import diagnostics as diag
from fmap_vpr.ros.recognizers import PreparedRecognizer
from fmap_vpr.sequence import SequenceParams


@dataclass
class RecognitionSnapshot:
    """The recognition node's state at one moment, as its diagnostics need it."""

    counts: Mapping[str, int]
    #: Rates (Hz) and increases over the rate window, and the window's span (s).
    rates: Mapping[str, float]
    window: Mapping[str, float]
    rate_span_s: float
    active: PreparedRecognizer | None
    db: ReferenceDatabase
    reference_db: str
    latency_mean_s: float
    latency_p95_s: float
    stamp_age_s: float
    last_problem: str
    #: The last problem happened within the rate window.
    problem_recent: bool
    #: What is being prepared, with the time so far; '' when nothing is.
    preparing: str
    size_values: Mapping[str, Any]
    prior_values: Mapping[str, Any]
    sequence: SequenceParams | None
    last_sequence: Any
    resets: Mapping[str, int]
    #: The ambiguity of the last accepted frame (None before one).
    ambiguity: Ambiguity | None = None
    #: Which threshold decided the frames (:meth:`DecidedBy.values`).
    decided: Mapping[str, Any] = field(default_factory=dict)


@dataclass
class DecidedBy:
    """Which threshold decided the last frame, and how many accepts each gave.

    ``last``: ``single``, ``sequence`` or ``on_track`` (:mod:`fmap_vpr.decisions`; '' before
    a frame or without a decision rule); ``accepted``: accepted frames per threshold.
    """

    last: str = ''
    accepted: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys((BY_SINGLE, BY_SEQUENCE, BY_ON_TRACK), 0))

    def add(self, result: Recognition) -> None:
        """Count one frame's decision."""
        self.last = result.decided_by
        if result.decided_by and result.candidates[0].accepted:
            self.accepted[result.decided_by] += 1

    def values(self) -> dict[str, Any]:
        """Return the diagnostics' values (``decided_by``, ``accepted_by_<threshold>``)."""
        return {'decided_by': self.last,
                **{f'accepted_by_{k}': v for k, v in self.accepted.items()}}


def mask_label(active: PreparedRecognizer | None) -> str:
    """Return how the logs and diagnostics name the mask in use."""
    if active is None:
        return 'none (waiting for feature_mask)'
    r = active.recognizer
    if r.mask is None:
        return f'all {r.db.num_maps} maps of {r.layer}'
    return f'{r.mask.label} {r.mask.kept.size}/{r.mask.num_maps} maps'


def recognition_status(s: RecognitionSnapshot) -> tuple[int, str, dict[str, Any]]:
    """Return (level, message, values) of the recognition node's diagnostics."""
    counts, window, active = s.counts, s.window, s.active
    problem = s.last_problem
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
    elif window.get('rejected', 0.0) > 0 and s.problem_recent:
        level, message = diag.WARN, f'rejecting frames: {problem}'
    elif counts['frames_in'] and frames_window == 0 and s.rate_span_s >= 2.0:
        level, message = diag.WARN, f'no images in the last {s.rate_span_s:.0f} s'
    if s.ambiguity is not None and s.ambiguity.ambiguous:
        message += (f'; ambiguous: the last accepted place has {len(s.ambiguity.rivals)} '
                    f'rival place(s) up to {s.ambiguity.distance_m:.0f} m away')
    if s.preparing:
        message += f'; preparing {s.preparing}'
    values = dict(counts, input_rate_hz=s.rates.get('frames_in', float('nan')),
                  processed_rate_hz=s.rates.get('processed', float('nan')),
                  drop_fraction_window=drop_fraction,
                  rate_window_s=s.rate_span_s, stamp_age_ms=s.stamp_age_s * 1e3,
                  latency_mean_ms=s.latency_mean_s * 1e3,
                  latency_p95_ms=s.latency_p95_s * 1e3, mask=mask_label(active),
                  mask_fingerprint=('' if active is None or active.mask is None
                                    else active.mask.fingerprint),
                  mask_source='none' if active is None else active.request.source,
                  preparing=s.preparing, reference_db=s.reference_db,
                  database_fingerprint=s.db.fingerprint, backbone=s.db.backbone,
                  layer=active.recognizer.layer if active is not None else s.db.layer,
                  references=len(s.db), last_error=problem, **s.size_values,
                  **s.prior_values,
                  index=active.recognizer.matcher.index_kind if active is not None else '')
    decision = None if active is None else active.recognizer.decision
    if decision is not None:
        values.update(decision_rule=decision.rule, threshold=decision.threshold,
                      threshold_source=decision.source,
                      on_track_threshold=decision.on_track_threshold(1.0)
                      if decision.rule == RULE_SEQUENCE else float('nan'), **s.decided)
        if decision.source == 'none':
            level = max(level, diag.WARN)
            message += ('; nothing is accepted: no calibrated acceptance threshold (no '
                        'mask, or a mask without one): calibrate, or set threshold')
    if s.sequence is not None:
        seq = s.last_sequence
        values.update(sequence_length=s.sequence.length,
                      sequence_frames_used=seq.frames_used if seq else 0,
                      sequence_warming_up=bool(seq.warming_up) if seq else True,
                      **{f'sequence_resets_{k}': v for k, v in s.resets.items()})
    return level, message, values
