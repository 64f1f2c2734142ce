"""Feature-extraction benchmark: where the time of one frame goes, per runtime and layer.

The input is one real 960x540 camera frame (Gardens Point ``day_right``; a synthetic frame
of that size when the datasets are absent). For each backbone with real weights, each
conv1..conv5 alias (and the default layer) and each runtime (torch, openvino), with
1 thread, these are timed round-robin (:func:`benchmarks.timing.time_interleaved`, so the
ratios see the same load):

* ``preprocess``: :meth:`~fmap_vpr.extractor.FeatureExtractor.prepare` (crop +
  antialiased resize into the uint8 batch the graph takes);
* ``forward``: the bare truncated network of that runtime on a ready (normalised float)
  input, nothing else: torch ``forward_to``, or for OpenVINO the network-only graph
  compiled here (:class:`BareOpenVINO`) with the properties of
  :class:`fmap_vpr.runtime.OpenVINORuntime` (f32 precision hint, 1 stream, LATENCY,
  N threads);
* ``graph``: the runtime call (normalise + network + pool5, one graph);
* ``total``: :meth:`~fmap_vpr.extractor.FeatureExtractor.describe_one` of the frame.

Derived (from the medians): normalise + pool = graph - forward; glue = total - preprocess -
graph (checks, copies, Python); ratio = total / bare OpenVINO forward of the same layer.

Also: batch-16 images/s with 2 threads per runtime, ``fmap-vpr build-db`` images/s per
runtime, and the start-up of an extractor (what a node builds) with a cold and a warm
model cache. Backbones without weights are timed with random weights, torch only, at
their default layer (their speed does not depend on the weight values once denormals are
flushed).
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from benchmarks.timing import fmt, summary, time_call, time_interleaved
from fmap_vpr import cli
from fmap_vpr.backbones import (
    DEFAULT_BACKBONE,
    Backbone,
    create_model,
    get_spec,
    list_backbones,
    locate_weights,
)
from fmap_vpr.errors import WeightsError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images, read_image
from fmap_vpr.runtime import CACHE_DIR_ENV, _no_telemetry, openvino_available

#: Where the datasets live (``$FMAP_VPR_SHARED/datasets``, default ``../shared/datasets``).
DATASETS = Path(os.environ.get('FMAP_VPR_SHARED',
                               Path(__file__).resolve().parents[2] / 'shared')) / 'datasets'
#: The frames the benchmark describes (960x540 RGB, as a camera gives them).
FRAME_FOLDER = DATASETS / 'gardens_point' / 'day_right'
DEFAULT_FRAME = FRAME_FOLDER / 'Image000.jpg'
FRAME_SIZE = (960, 540)
#: Backbones with real weights in the environment (pip weight packages).
REAL_WEIGHT_BACKBONES = ('mobilenet_v2', 'efficientnet_lite0')
RANDOM_LABEL = 'random weights (timing only)'
#: Targets: describe_one <= 1.5x the bare OpenVINO forward (default layer,
#: 1 thread); preprocessing under 1 ms per 960x540 frame.
TARGET_RATIO = 1.5
TARGET_PREPROCESS_MS = 1.0
#: Distinct frames of the preprocessing stream (cycled; fewer for fewer calls).
PREPROCESS_FRAMES = 100
#: Paced preprocessing: the thread sleeps a 30 Hz camera's gap before each of these calls.
PACED_GAP_S = 1.0 / 30.0
PACED_CALLS = 100
#: Compiled-model properties compared between the runtime and the bare network.
OV_PROPERTIES = ('PERFORMANCE_HINT', 'INFERENCE_PRECISION_HINT', 'NUM_STREAMS',
                 'INFERENCE_NUM_THREADS')
BUILD_DB_LINE = re.compile(r'described (\d+) images in ([\d.]+) s: ([\d.]+) images/s')


def runtimes_available() -> tuple[str, ...]:
    """Return the runtimes to time: torch, and openvino when it is installed."""
    return ('torch', 'openvino') if openvino_available() else ('torch',)


# ------------------------------------------------------------------------------ inputs
def synthetic_frame(size: tuple[int, int] = FRAME_SIZE, seed: int = 0) -> np.ndarray:
    """Return a deterministic blocky RGB uint8 frame of ``size`` (W, H)."""
    rng = np.random.default_rng(seed)
    w, h = size
    base = rng.integers(0, 256, size=(h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(np.repeat(np.repeat(base, 8, axis=0), 8, axis=1)[:h, :w])


def load_frame(path: str | Path | None = None, size: tuple[int, int] = FRAME_SIZE
               ) -> tuple[np.ndarray, str]:
    """Return an RGB uint8 frame and where it came from.

    Reads ``path`` (default :data:`DEFAULT_FRAME`); without the file a deterministic
    synthetic frame of ``size`` (W, H) is used, and the source says so.
    """
    path = Path(path) if path is not None else DEFAULT_FRAME
    if path.is_file():
        return read_image(path), str(path)
    w, h = size
    return synthetic_frame(size), f'synthetic {w}x{h} (no {path})'


def load_frames(count: int, folder: str | Path | None = None,
                size: tuple[int, int] = FRAME_SIZE) -> tuple[list[np.ndarray], str]:
    """Return ``count`` distinct frames of ``folder`` (default :data:`FRAME_FOLDER`).

    Without the folder, ``count`` synthetic frames of ``size`` are used.
    """
    folder = Path(folder) if folder is not None else FRAME_FOLDER
    if folder.is_dir():
        paths = list_images(folder)[:count]
        if len(paths) == count:
            return [read_image(p) for p in paths], f'{folder} ({count} frames)'
    w, h = size
    return ([synthetic_frame(size, seed) for seed in range(count)],
            f'synthetic {w}x{h} (no {folder})')


def layers_to_time(backbone: str, all_aliases: bool = True) -> list[tuple[str, str]]:
    """(label, canonical layer) pairs: the default layer, then conv1..convN aliases.

    A layer reached by several names is timed once; its label lists them
    (e.g. ``default=conv2``).
    """
    spec = get_spec(backbone)
    names: dict[str, list[str]] = {spec.default_layer: ['default']}
    if all_aliases:
        for alias, target in spec.aliases.items():
            if alias.startswith('conv'):
                names.setdefault(target, []).append(alias)
    else:  # only name the default layer's aliases
        names[spec.default_layer] += [a for a, t in spec.aliases.items()
                                      if t == spec.default_layer and a.startswith('conv')]
    return [('='.join(labels), layer) for layer, labels in names.items()]


def has_weights(backbone: str) -> bool:
    """Whether ``backbone``'s weights can be found (never downloads)."""
    try:
        locate_weights(backbone)
    except WeightsError:
        return False
    return True


@contextlib.contextmanager
def model_cache(folder: str | Path) -> Iterator[Path]:
    """Point the runtime's model cache (``$FMAP_VPR_CACHE_DIR``) at ``folder`` meanwhile."""
    old = os.environ.get(CACHE_DIR_ENV)
    os.environ[CACHE_DIR_ENV] = str(folder)
    try:
        yield Path(folder)
    finally:
        if old is None:
            os.environ.pop(CACHE_DIR_ENV, None)
        else:
            os.environ[CACHE_DIR_ENV] = old


# ------------------------------------------------------------------------------ bare network
class TruncatedNet(nn.Module):
    """The backbone up to ``layer`` on a normalised (N, 3, H, W) input: the network alone."""

    def __init__(self, model: Backbone, layer: str) -> None:
        super().__init__()
        self.model = model
        self.layer = layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Activations (N, C, h, w) of the layer."""
        return self.model.forward_to(x, self.layer)


def openvino_config(threads: int) -> dict:
    """Compile properties of :class:`fmap_vpr.runtime.OpenVINORuntime` (without its cache)."""
    import openvino as ov
    import openvino.properties as props
    import openvino.properties.hint as hints
    return {hints.performance_mode: hints.PerformanceMode.LATENCY,
            hints.inference_precision: ov.Type.f32,
            props.num_streams: 1,
            props.inference_num_threads: int(threads)}


def compiled_properties(compiled: object) -> dict[str, str]:
    """Return the :data:`OV_PROPERTIES` of an OpenVINO compiled model, as text."""
    return {name: str(compiled.get_property(name)) for name in OV_PROPERTIES}


class BareOpenVINO:
    """The truncated network alone, converted and compiled like the runtime's graph.

    Same static batch-1 shape as the runtime's single-frame graph, f32 precision hint,
    1 stream, LATENCY mode and thread count; the input is the normalised float (1, 3, H, W)
    frame, the output the layer's activations (no normalisation, no pooling).
    """

    def __init__(self, model: Backbone, layer: str, input_size: tuple[int, int],
                 threads: int) -> None:
        import openvino as ov
        h, w = input_size
        example = torch.zeros((1, 3, h, w), dtype=torch.float32)
        with _no_telemetry(), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter('ignore', torch.jit.TracerWarning)
            warnings.simplefilter('ignore', DeprecationWarning)
            converted = ov.convert_model(TruncatedNet(model, layer).eval(),
                                         example_input=example,
                                         input=[(ov.PartialShape([1, 3, h, w]), ov.Type.f32)])
        self.compiled = ov.Core().compile_model(converted, 'CPU', openvino_config(threads))
        self.request = self.compiled.create_infer_request()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Return the activations of a ready float32 (1, 3, H, W) input."""
        return self.request.infer({0: x}, share_inputs=True)[0]


# ------------------------------------------------------------------------------ per layer
def _derived(row: dict) -> dict:
    """Figures derived from a row's medians (ms): in-graph normalise+pool, glue, ratios."""
    med = {k: row[k]['median_ms'] for k in ('preprocess', 'forward', 'graph', 'total')}
    bare = row.get('bare_openvino_forward')
    out = {'norm_pool_ms': med['graph'] - med['forward'],
           'glue_ms': med['total'] - med['preprocess'] - med['graph'],
           'ratio_to_own_forward': med['total'] / med['forward'],
           'ratio_to_bare_openvino': (med['total'] / bare['median_ms']) if bare else None}
    return out


def time_layer(backbone: str, label: str, layer: str, frame: np.ndarray,
               runtimes: Sequence[str], threads: int = 1, repeats: int = 20,
               max_seconds: float = 8.0, model: Backbone | None = None) -> list[dict]:
    """One row per runtime for ``backbone``/``layer``: the four timings and the ratios.

    Every function of every runtime is timed in the same round-robin, so the ratio of a
    runtime's ``total`` to the bare OpenVINO forward is measured in one run. ``model``
    (random weights) replaces the backbone's own weights.
    """
    torch.set_num_threads(int(threads))
    first = FeatureExtractor(backbone, layer, batch_size=1, runtime=runtimes[0],
                             num_threads=threads, model=model)
    extractors = {runtimes[0]: first}
    for name in runtimes[1:]:
        extractors[name] = FeatureExtractor(backbone, layer, batch_size=1, runtime=name,
                                             num_threads=threads, model=first.model)
    batch = first.prepare([frame])
    x = first.preprocess([frame])
    x_np = np.ascontiguousarray(x.numpy())
    with torch.inference_mode():
        reference = first.model.forward_to(x, first.layer).numpy()

    def torch_forward() -> torch.Tensor:
        with torch.inference_mode():
            return first.model.forward_to(x, first.layer)

    fns: dict[str, Callable[[], object]] = {'preprocess': lambda: first.prepare([frame]),
                                            'torch.forward': torch_forward}
    bare = None
    check: dict = {}
    if 'openvino' in runtimes:
        bare = BareOpenVINO(first.model, first.layer, first.input_size, threads)
        fns['openvino.forward'] = lambda: bare(x_np)
        got = np.asarray(bare(x_np))
        check = {'bare_max_rel_diff': float(np.abs(got - reference).max()
                                            / max(float(np.abs(reference).max()), 1e-12)),
                 'bare_properties': compiled_properties(bare.compiled),
                 'runtime_properties': compiled_properties(
                     extractors['openvino'].runtime.compiled)}
        check['same_properties'] = check['bare_properties'] == check['runtime_properties']
    for name, ext in extractors.items():
        fns[f'{name}.graph'] = lambda ext=ext: ext.runtime(batch)
        fns[f'{name}.total'] = lambda ext=ext: ext.describe_one(frame)
    t = time_interleaved(fns, repeats=repeats, warmup=2, max_seconds=max_seconds)
    rows = []
    for name, ext in extractors.items():
        row = {'runtime': name, 'backbone': backbone, 'layer': ext.layer, 'label': label,
               'maps': ext.num_maps, 'input_size': list(ext.input_size), 'threads': threads,
               'weights': 'real' if model is None else RANDOM_LABEL,
               'default': backbone == DEFAULT_BACKBONE and ext.layer == ext.spec.default_layer,
               'preprocess': t['preprocess'], 'forward': t[f'{name}.forward'],
               'graph': t[f'{name}.graph'], 'total': t[f'{name}.total'],
               'bare_openvino_forward': t.get('openvino.forward'), **check}
        row.update(_derived(row))
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------ preprocessing
def time_preprocessing(backbone: str, frames: Sequence[np.ndarray], runtime: str = 'auto',
                       threads: int = 1, calls: int = 300, warmup: int = 20,
                       paced_calls: int = PACED_CALLS) -> dict:
    """``prepare`` of a stream of distinct frames: back to back, between network calls, paced.

    ``stream``: ``prepare`` of each frame in turn (``frames`` cycled), as a camera gives
    them: every call sees a frame it has not just resized. ``pipeline``: the same, each
    call followed by the runtime's graph on its batch (what ``describe_one`` does per
    frame): the network's working set has evicted the resize's code and data from the
    caches each time. ``paced``: each call after the thread slept :data:`PACED_GAP_S` (a
    30 Hz camera's gap; ``min(calls, paced_calls)`` calls): the same work then takes
    longer, its code and data gone from the caches and the core idle (slower still on a
    virtual machine, where the host reclaims an idle core). Figures in ms; the first
    ``warmup`` calls are not counted.
    """
    torch.set_num_threads(int(threads))
    ext = FeatureExtractor(backbone, batch_size=1, runtime=runtime, num_threads=threads)
    out: dict[str, dict] = {}
    for mode in ('stream', 'pipeline', 'paced'):
        times = []
        for k in range(warmup + (min(calls, paced_calls) if mode == 'paced' else calls)):
            frame = frames[k % len(frames)]
            if mode == 'paced':
                time.sleep(PACED_GAP_S)
            t0 = time.perf_counter()
            batch = ext.prepare([frame])
            elapsed = time.perf_counter() - t0
            if mode == 'pipeline':
                ext.runtime(batch)
            if k >= warmup:
                times.append(elapsed * 1e3)
        out[mode] = summary(times)
    return {'backbone': backbone, 'runtime': ext.runtime.name, 'threads': int(threads),
            'frames': len(frames), 'input_size': list(ext.input_size), **out}


# ------------------------------------------------------------------------------ throughput
def time_batches(backbone: str, frames: Sequence[np.ndarray], runtimes: Sequence[str],
                 threads: int = 2, repeats: int = 8, max_seconds: float = 8.0) -> list[dict]:
    """``describe`` of one batch of ``frames`` per runtime: ms per image and images/s."""
    torch.set_num_threads(int(threads))
    rows = []
    model = None
    for name in runtimes:
        ext = FeatureExtractor(backbone, batch_size=len(frames), runtime=name,
                               num_threads=threads, model=model)
        model = ext.model
        t = time_call(lambda ext=ext: ext.describe(frames), repeats=repeats, warmup=1,
                      max_seconds=max_seconds)
        rows.append({'runtime': name, 'backbone': backbone, 'layer': ext.layer,
                     'threads': threads, 'batch': len(frames), 'batch_ms': t,
                     'ms_per_image': t['median_ms'] / len(frames),
                     'images_per_s': 1000.0 * len(frames) / t['median_ms']})
    return rows


def run_build_db(folder: str | Path, out_dir: str | Path, runtimes: Sequence[str],
                 threads: int = 2, batch: int = 16) -> list[dict]:
    """``fmap-vpr build-db`` of ``folder`` per runtime; the images/s it prints."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in runtimes:
        text = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(text):
            rc = cli.main(['build-db', '--images', str(folder), '--out',
                           str(out_dir / f'build_db_{name}.npz'), '--runtime', name,
                           '--batch-size', str(batch), '--threads', str(threads), '--quiet'])
        wall = time.perf_counter() - t0
        found = BUILD_DB_LINE.search(text.getvalue())
        if rc != 0 or found is None:
            raise RuntimeError(f'fmap-vpr build-db --runtime {name} failed ({rc}): '
                               f'{text.getvalue()[-500:]}')
        rows.append({'runtime': name, 'images': int(found.group(1)),
                     'seconds': float(found.group(2)), 'images_per_s': float(found.group(3)),
                     'printed': found.group(0), 'wall_s': wall, 'threads': threads,
                     'batch': batch})
    return rows


def time_startup(backbone: str, runtimes: Sequence[str], threads: int = 1,
                 root: str | Path | None = None) -> list[dict]:
    """Seconds to build a node's extractor and warm it up, cold and warm model cache.

    Cold: an empty cache folder (the OpenVINO model is converted and compiled); warm: the
    same folder again. The node does the same at start (construct + one warm-up frame).
    """
    torch.set_num_threads(int(threads))
    rows = []
    with tempfile.TemporaryDirectory(dir=root, prefix='startup-cache-') as tmp:
        for name in runtimes:
            cache = Path(tmp) / name
            for state in ('cold', 'warm') if name != 'torch' else ('no cache',):
                before = sum(1 for p in cache.rglob('*') if p.is_file())
                with model_cache(cache):
                    t0 = time.perf_counter()
                    ext = FeatureExtractor(backbone, batch_size=1, runtime=name,
                                           num_threads=threads)
                    built = time.perf_counter() - t0
                    h, w = ext.input_size
                    ext.describe([np.zeros((h, w, 3), dtype=np.uint8)])
                    total = time.perf_counter() - t0
                rows.append({'runtime': name, 'cache': state, 'construct_s': built,
                             'startup_s': total, 'cache_files_before': before,
                             'cache_files_after': sum(1 for p in cache.rglob('*')
                                                      if p.is_file())})
                del ext
    return rows


# ------------------------------------------------------------------------------ the section
def _plan(names: Sequence[str], all_layers: bool, random_weights: bool, log: Callable
          ) -> tuple[list[tuple[str, str, str, bool]], list[dict]]:
    """(backbone, label, layer, real weights) to time: every default layer first."""
    first, later, skipped = [], [], []
    for backbone in names:
        real = has_weights(backbone)
        if not real and not random_weights:
            skipped.append({'backbone': backbone, 'reason': 'no weights'})
            log(f'extract {backbone}: skipped (no weights)')
            continue
        for i, (label, layer) in enumerate(layers_to_time(backbone, all_layers and real)):
            (first if i == 0 else later).append((backbone, label, layer, real))
    return first + later, skipped


def bench_extraction(backbones: Sequence[str] | None = None,
                     frame_path: str | Path | None = None, threads: int = 1,
                     batch_threads: int = 2, batch: int = 16, repeats: int = 20,
                     max_seconds: float = 8.0, random_weights: bool = True,
                     all_layers: bool = True, build_db_folder: str | Path | None = None,
                     out_dir: str | Path | None = None, budget_s: float | None = 420.0,
                     preprocess_calls: int = 300, log: Callable = print) -> dict:
    """Time feature extraction per runtime, backbone and layer (see the module docstring).

    ``backbones`` defaults to every registered one; those without weights are timed with
    random weights (if ``random_weights``), torch only, at their default layer. Default
    layers are timed first; once ``budget_s`` seconds have passed the remaining layers are
    skipped (listed in ``skipped``). ``build_db_folder`` (with ``out_dir``) also runs
    ``fmap-vpr build-db`` on it per runtime. ``preprocess_calls``: calls of each
    :func:`time_preprocessing` measurement. Returns ``{'rows', 'throughput', 'build_db',
    'startup', 'frame', ...}``.
    """
    saved_threads = torch.get_num_threads()
    torch.set_flush_denormal(True)
    runtimes = runtimes_available()
    frame, source = load_frame(frame_path)
    names = list(backbones) if backbones is not None else list_backbones()
    plan, skipped = _plan(names, all_layers, random_weights, log)
    rows: list[dict] = []
    start = time.perf_counter()
    try:
        for backbone, label, layer, real in plan:
            if budget_s is not None and rows and time.perf_counter() - start > budget_s:
                skipped.append({'backbone': backbone, 'layer': layer,
                                'reason': f'time budget of {budget_s:.0f} s used up'})
                log(f'extract {backbone}/{layer}: skipped (time budget)')
                continue
            if not real:
                torch.manual_seed(0)
            try:
                got = time_layer(backbone, label, layer, frame,
                                 runtimes if real else ('torch',), threads, repeats,
                                 max_seconds, model=None if real else create_model(backbone))
            except Exception as exc:  # noqa: BLE001 - report and go on with the others
                skipped.append({'backbone': backbone, 'layer': layer,
                                'reason': f'{type(exc).__name__}: {exc}'})
                log(f'extract {backbone}/{layer}: skipped ({exc})')
                continue
            for row in got:
                ratio = row['ratio_to_bare_openvino']
                log(f'extract {row["runtime"]:8s} {backbone:18s} {label:16s} {layer:18s} '
                    f'C={row["maps"]:4d} prep {row["preprocess"]["median_ms"]:.2f} fwd '
                    f'{row["forward"]["median_ms"]:.2f} graph {row["graph"]["median_ms"]:.2f} '
                    f'total {fmt(row["total"])}'
                    + (f' = x{ratio:.2f} bare OV' if ratio else '')
                    + ('' if real else f'  [{RANDOM_LABEL}]'))
            rows += got
        real_names = [b for b in names if has_weights(b)]
        stream, stream_source = load_frames(min(PREPROCESS_FRAMES, preprocess_calls),
                                            size=frame.shape[1::-1])
        preprocessing = time_preprocessing(DEFAULT_BACKBONE, stream, threads=threads,
                                           calls=preprocess_calls)
        preprocessing['source'] = stream_source
        log(f'extract preprocessing {len(stream)} frames: stream '
            f'{fmt(preprocessing["stream"])}, pipeline {fmt(preprocessing["pipeline"])}, '
            f'paced {fmt(preprocessing["paced"])}')
        del stream
        frames, batch_source = load_frames(batch, size=frame.shape[1::-1])
        throughput = []
        for backbone in real_names:
            throughput += time_batches(backbone, frames, runtimes, batch_threads,
                                       max_seconds=max_seconds)
        for r in throughput:
            log(f'extract batch {r["batch"]} {r["runtime"]:8s} {r["backbone"]:18s} '
                f'{r["threads"]} threads: {r["ms_per_image"]:.2f} ms/img, '
                f'{r["images_per_s"]:.1f} images/s')
        build_db = []
        if build_db_folder is not None and out_dir is not None:
            build_db = run_build_db(build_db_folder, out_dir, runtimes, batch_threads, batch)
            for r in build_db:
                log(f'extract build-db {r["runtime"]}: {r["printed"]}')
        startup = time_startup(DEFAULT_BACKBONE, runtimes, threads, out_dir)
        for r in startup:
            log(f'extract start-up {r["runtime"]} ({r["cache"]}): {r["startup_s"]:.2f} s')
    finally:
        torch.set_num_threads(saved_threads)
    return {'threads': int(threads), 'batch_threads': int(batch_threads), 'batch': int(batch),
            'runtimes': list(runtimes), 'frame': source, 'frame_shape': list(frame.shape),
            'batch_frames': batch_source, 'rows': rows, 'throughput': throughput,
            'preprocessing': preprocessing, 'build_db': build_db,
            'build_db_folder': None if build_db_folder is None else str(build_db_folder),
            'startup': startup, 'skipped': skipped,
            'target_ratio': TARGET_RATIO, 'target_preprocess_ms': TARGET_PREPROCESS_MS,
            'seconds': time.perf_counter() - start}
