"""End-to-end ROS 2 benchmarks: bag player -> node processes -> place_match / feature_mask.

Set-up (cached under the output folder, rebuilt when its inputs change):

* a rosbag2 (MCAP) of Gardens Point ``day_right`` (raw ``sensor_msgs/Image`` rgb8,
  960x540, on ``/camera/image_raw``; ``/ground_truth/pose`` in frame ``route``, x = the
  place index), its 200 frames cycled to :data:`BAG_FRAMES` (10 s at 90 Hz), written by
  :func:`fmap_vpr.bags.convert` at 1 frame per bag second, so that playback ``rate`` =
  frames per second;
* a reference database of ``day_left`` built with ``fmap-vpr build-db`` (default backbone
  and layer, default runtime).

The nodes run as separate processes (``recognition_node`` / ``calibration_node`` console
scripts through :class:`fmap_vpr.ros.launcher.NodeProcess`, ``--params-file
config/default.yaml``), as on a robot; the :class:`~fmap_vpr.ros.player.BagPlayer` (s) and
the subscribers run in this process, after :func:`fmap_vpr.ros.dds.apply_shm_profile` so
that whole frames go over shared memory.

Latency of a frame = the monotonic time at which this process received its ``place_match``
minus the monotonic time at which the player handed the image to ``publish``. The node
stamps ``place_match`` with the image's header stamp, and the player's recorded publish time
of each stamp maps bag time to wall time exactly (the bag stamps are synthetic and unique,
the player does not restamp). So the figure is "image published -> place_match delivered",
i.e. image transport + queueing + conversion + CNN + matching + place_match transport.

Answered = images whose ``place_match`` arrived; drops = published - answered, split with
the node's ``/diagnostics`` counters into DDS losses (published - ``frames_in``) and frames
the node overwrote in its one-slot buffer (``dropped``). CPU (% of one core, and CPU ms per
answered frame) and memory of each node process come from ``/proc/<pid>``.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import shutil
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

from benchmarks.extraction import DATASETS
from fmap_vpr import cli
from fmap_vpr.bags import ConvertOptions, bag_info, convert
from fmap_vpr.bags.sources import FrameAlignedFolder, Selection, SourceFrame, synthetic_stamp_ns
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.images import list_images, read_image
from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.ros.launcher import NodeProcess
from fmap_vpr.ros.mask_msg import msg_to_mask
from fmap_vpr.ros.player import BagPlayer
from fmap_vpr.ros.qos import MASK_QOS, OUTPUT_QOS
from fmap_vpr.runtime import CACHE_DIR_ENV

GARDENS_POINT = DATASETS / 'gardens_point'
IMAGE_TOPIC = '/camera/image_raw'
POSE_TOPIC = '/ground_truth/pose'
REPO = Path(__file__).resolve().parents[1]
PARAMS_FILE = REPO / 'config' / 'default.yaml'
#: Rates of the single-node run (Hz), each played for :data:`PLAY_SECONDS`.
DEFAULT_RATES = (30, 60, 90)
PLAY_SECONDS = 10.0
#: Frames in the query bag: 10 s at the highest rate.
BAG_FRAMES = 900
#: Latency targets: one node at 60 Hz, two nodes at 30 Hz.
TARGET_HZ = 60.0
TWO_NODES_HZ = 30.0
TARGET_ANSWERED_PERCENT = 98.0
TARGET_P95_MS = 25.0
CLK_TCK = os.sysconf('SC_CLK_TCK')


# ------------------------------------------------------------------------------ inputs
@dataclass
class CycledFolder(FrameAlignedFolder):
    """A frame-aligned folder played ``length`` frames long: frame i shows place i % n."""

    length: int = 0

    def __len__(self) -> int:
        """Return the number of frames played (``length``)."""
        return self.length

    def frames(self, selection: Selection) -> Iterator[SourceFrame]:
        """Yield the selected frames; the pose x is the place (file) index."""
        n = len(self.files)
        for index in range(self.length):
            if selection.past_end(index):
                return
            if selection.keep(index):
                path = self.files[index % n]
                yield SourceFrame(index, synthetic_stamp_ns(index, self.fps),
                                  lambda p=path: read_image(p),
                                  position=(float(index % n), 0.0, 0.0))


#: Frames per sequence of the node run with sequence matching on.
SEQUENCE_LENGTH = 10


def prepare_inputs(out_dir: str | Path, frames: int = BAG_FRAMES,
                   query: str | Path | None = None, reference: str | Path | None = None,
                   log: Callable = print) -> dict:
    """Build (or reuse) the query bag and the reference DB; return their paths and sizes."""
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    query = Path(query) if query is not None else GARDENS_POINT / 'day_right'
    reference = Path(reference) if reference is not None else GARDENS_POINT / 'day_left'
    bag = out_dir / f'bag_{query.name}_{frames}'
    db = out_dir / f'db_{reference.name}.npz'
    stamp = out_dir / 'inputs.json'
    want = {'query': str(query), 'reference': str(reference), 'frames': int(frames),
            'bag': str(bag), 'db': str(db)}
    have = json.loads(stamp.read_text()) if stamp.is_file() else {}
    t0 = time.perf_counter()
    bag_of = [want['query'], want['frames'], 'cycled']
    if have.get('bag_of') != bag_of or not bag.is_dir():
        source = CycledFolder('gardens-point', query, files=list_images(query), fps=1.0,
                              length=int(frames),
                              custom={'fps': '1.0', 'sequence': query.name, 'cycled': 'yes'})
        stats = convert(source, bag, ConvertOptions(overwrite=True, progress=False))
        log(f'wrote bag {bag}: {stats.frames} frames, {stats.bytes / 2**20:.0f} MiB, '
            f'{stats.seconds:.1f} s')
        have['bag_of'] = bag_of
        stamp.write_text(json.dumps(have))
    if have.get('db_of') != want['reference'] or not db.is_file():
        rc = cli.main(['build-db', '--images', str(reference), '--out', str(db), '--quiet',
                       '--threads', '2'])
        if rc != 0:
            raise RuntimeError(f'fmap-vpr build-db failed ({rc})')
        have['db_of'] = want['reference']
        stamp.write_text(json.dumps(have))
    info = bag_info(bag)
    ref = ReferenceDatabase.load(db)
    first = read_image(list_images(query)[0])
    return {**want, 'bag_frames': int(info['topics'][IMAGE_TOPIC]['count']),
            'frame_size': [int(first.shape[1]), int(first.shape[0])],
            'places': len(list_images(query)), 'references': len(ref),
            'backbone': ref.backbone, 'layer': ref.layer, 'maps': ref.num_maps,
            'prepare_s': time.perf_counter() - t0}


# ------------------------------------------------------------------------------ processes
def proc_sample(pid: int | str = 'self') -> dict:
    """CPU seconds (user + system), resident and peak resident MiB of a process."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
        cpu = (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime
        status = Path(f'/proc/{pid}/status').read_text()
        mem = {k: int(v.split()[0]) / 1024 for k, v in
               (line.split(':', 1) for line in status.splitlines() if ':' in line)
               if k in ('VmRSS', 'VmHWM')}
    except (OSError, ValueError, IndexError):
        return {'t': time.monotonic(), 'cpu_s': float('nan'), 'rss_mib': float('nan'),
                'hwm_mib': float('nan')}
    return {'t': time.monotonic(), 'cpu_s': cpu, 'rss_mib': mem.get('VmRSS', float('nan')),
            'hwm_mib': mem.get('VmHWM', float('nan'))}


def cpu_percent(a: dict, b: dict) -> float:
    """CPU use between two :func:`proc_sample` results, % of one core."""
    dt = b['t'] - a['t']
    return 100.0 * (b['cpu_s'] - a['cpu_s']) / dt if dt > 0 else float('nan')


def start_recognition_node(out_dir: Path, db: str | Path, domain_id: int, *,
                           namespace: str = '', name: str = '', params: Sequence[str] = (),
                           cache_dir: str | Path | None = None) -> NodeProcess:
    """Start ``recognition_node`` with ``config/default.yaml`` and the bench's DB.

    In the root namespace its ``image`` is remapped to :data:`IMAGE_TOPIC`; in
    ``namespace`` it keeps ``<namespace>/image``. ``name`` renames the node (distinct
    ``/diagnostics``), ``params`` are ``name:=value`` overrides, ``cache_dir`` its model
    cache.
    """
    args = ['--params-file', str(PARAMS_FILE), '-p', f'reference_db:={Path(db).resolve()}']
    args += ['-r', f'__ns:={namespace}'] if namespace else ['-r', f'image:={IMAGE_TOPIC}']
    if name:
        args += ['-r', f'__node:={name}']
    for p in params:
        args += ['-p', p]
    env = {'ROS_DOMAIN_ID': str(domain_id)}
    if cache_dir is not None:
        env[CACHE_DIR_ENV] = str(cache_dir)
    tag = (namespace.strip('/') + '_') if namespace else ''
    return NodeProcess('recognition_node', args, env=env, cwd=out_dir,
                       log_path=out_dir / f'{tag}{name or "recognition_node"}.log')


def wait_ready(node: NodeProcess, t_start: float, timeout: float = 180.0) -> float:
    """Wait for the node's ``ready:`` line; return the seconds since ``t_start``."""
    node.wait_for_line('ready:', timeout=timeout)
    return time.monotonic() - t_start


def wait_full_speed(node: NodeProcess, t_start: float, timeout: float = 120.0) -> float:
    """Wait until the node resizes with torch's kernel; return the seconds since ``t_start``.

    A node that started without torch (OpenVINO from the model cache) logs when it has
    loaded it in the background; one that did not (cold cache, torch runtime) is at full
    speed once ready. Measure rates only from here.
    """
    node.wait_for_line('spinning with the', timeout=timeout)  # after the start-up lines
    if 'started without torch' in node.output:
        node.wait_for_line('torch loaded in the background', timeout=timeout)
    return time.monotonic() - t_start


# ------------------------------------------------------------------------------ rclpy side
def cdr_stamp_ns(data: bytes) -> int:
    """Header stamp (ns) of a serialised message whose first field is a std_msgs/Header."""
    sec, nanosec = struct.unpack_from('<iI' if data[1] == 1 else '>iI', data, 4)
    return sec * 1_000_000_000 + nanosec


class StampRecorder:
    """Stands in for a player's publisher: records when each stamp is handed to publish."""

    def __init__(self, publisher: object, on_first: Callable[[], None] | None = None) -> None:
        self.publisher = publisher
        self.sent: dict[int, float] = {}
        self.order: list[int] = []
        self.on_first = on_first

    def publish(self, data: bytes) -> None:
        """Publish ``data`` and note the monotonic time its stamp was handed over."""
        stamp = cdr_stamp_ns(data)
        if self.on_first is not None and not self.order:
            self.on_first()
        t = time.monotonic()
        self.publisher.publish(data)
        self.sent[stamp] = t
        self.order.append(stamp)

    def __getattr__(self, name: str) -> object:
        return getattr(self.publisher, name)


class Client:
    """The bench's own ROS side: a private context, a node and an executor thread."""

    def __init__(self, domain_id: int) -> None:
        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        apply_shm_profile()
        self.context = Context()
        rclpy.init(context=self.context, domain_id=int(domain_id))
        self.node = rclpy.create_node('fmap_vpr_bench', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        self.diagnostics: list[tuple[float, str, dict]] = []
        self._diag_lock = threading.Lock()
        self._watching = False

    def _spin(self) -> None:
        with contextlib.suppress(ExternalShutdownException, RuntimeError):
            self.executor.spin()

    def watch_diagnostics(self) -> None:
        """Keep the name and key/values of every ``/diagnostics`` status from now on."""
        if self._watching:
            return
        self._watching = True

        def on_diag(msg: DiagnosticArray) -> None:
            t = time.monotonic()
            with self._diag_lock:
                for status in msg.status:
                    self.diagnostics.append((t, status.name,
                                             {kv.key: kv.value for kv in status.values}))
        self.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 50)

    def diagnostics_after(self, t: float, name_part: str, timeout: float = 4.0) -> dict | None:
        """Return the first status values named with ``name_part`` received after ``t``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._diag_lock:
                for when, name, values in self.diagnostics:
                    if when > t and name_part in name:
                        return values
            time.sleep(0.05)
        return None

    def wait_publisher(self, topic: str, timeout: float = 30.0) -> bool:
        """Wait until ``topic`` has a publisher (the node's)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.node.count_publishers(topic) > 0:
                return True
            time.sleep(0.05)
        return False

    def player(self, bag: Path, rate: float, start: float, frames: int, topics: Sequence[str],
               wait: float, on_first: Callable[[], None] | None = None,
               remap: dict[str, str] | None = None
               ) -> tuple[BagPlayer, dict[str, StampRecorder], dict]:
        """Return a BagPlayer of ``frames`` bag seconds whose publishers note publish times.

        ``on_first`` is called just before the first message of the first topic goes out;
        ``remap`` publishes bag topics under other names (``BagPlayer(remap=...)``).
        """
        player = BagPlayer(bag, self.node, rate=rate, start=start, duration=float(frames),
                           topics=topics, wait_for_subscribers=wait, remap=remap)
        originals = dict(player.publishers)
        recorders = {topic: StampRecorder(pub, on_first if i == 0 else None)
                     for i, (topic, pub) in enumerate(originals.items())}
        player.publishers.update(recorders)
        return player, recorders, originals

    @staticmethod
    def close_player(player: BagPlayer, originals: dict) -> None:
        """Stop ``player``, give it back its own publishers and destroy them."""
        player.stop()
        player.publishers.update(originals)
        player.close()

    def close(self) -> None:
        """Stop the executor and shut the context down."""
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(5.0)


class Stream:
    """One camera: the node that answers it, where its images go, its place_match."""

    def __init__(self, client: Client, node: NodeProcess, namespace: str = '',
                 name: str = 'recognition_node') -> None:
        self.node = node
        self.namespace = namespace
        self.name = name
        self.remap = {IMAGE_TOPIC: f'{namespace}/image'} if namespace else None
        self.match_topic = f'{namespace}/place_match'
        self.received: list[tuple[float, int]] = []
        self.lock = threading.Lock()
        self.diag_before: dict | None = None

        def on_match(msg: PointCloud2) -> None:
            t = time.monotonic()
            with self.lock:
                self.received.append((t, msg.header.stamp.sec * 1_000_000_000
                                      + msg.header.stamp.nanosec))
        client.node.create_subscription(PointCloud2, self.match_topic, on_match, OUTPUT_QOS)

    @property
    def diag_name(self) -> str:
        """The start of the node's ``/diagnostics`` status name."""
        return f'{self.name}: '

    def take(self) -> list[tuple[float, int]]:
        """Return the place_match arrivals so far and forget them."""
        with self.lock:
            got, self.received = self.received, []
        return got

    def count(self) -> int:
        """Return the number of place_match arrivals so far."""
        with self.lock:
            return len(self.received)


def latency_stats(values_s: Sequence[float]) -> dict:
    """p50 / p95 / mean / min / max in ms of latencies given in seconds."""
    if not len(values_s):
        return {'n': 0, 'p50_ms': float('nan'), 'p95_ms': float('nan'),
                'mean_ms': float('nan'), 'min_ms': float('nan'), 'max_ms': float('nan')}
    a = np.asarray(values_s) * 1e3
    return {'n': int(a.size), 'p50_ms': float(np.percentile(a, 50)),
            'p95_ms': float(np.percentile(a, 95)), 'mean_ms': float(a.mean()),
            'min_ms': float(a.min()), 'max_ms': float(a.max())}


def _int(values: dict | None, key: str) -> int | None:
    try:
        return int(values[key]) if values is not None else None
    except (KeyError, ValueError):
        return None


def _delta(after: dict | None, before: dict | None, key: str) -> int | None:
    a, b = _int(after, key), _int(before, key)
    return None if a is None or b is None else a - b


def stream_row(rate: float, sent: dict[int, float], got: list[tuple[float, int]],
               node_before: dict, node_after: dict) -> dict:
    """Figures of one stream at one rate from publish times, arrivals and CPU samples."""
    first: dict[int, float] = {}
    for t, stamp in got:
        if stamp in sent and stamp not in first:
            first[stamp] = t
    lat = [t - sent[s] for s, t in first.items()]
    t_pub = sorted(sent.values())
    span = t_pub[-1] - t_pub[0] if len(t_pub) > 1 else float('nan')
    answered = len(first)
    cpu_s = node_after['cpu_s'] - node_before['cpu_s']
    return {'rate_hz': rate, 'published': len(sent), 'answered': answered,
            'answered_percent': 100.0 * answered / len(sent) if sent else float('nan'),
            'drops': len(sent) - answered,
            'publish_hz': (len(t_pub) - 1) / span if span > 0 else float('nan'),
            'latency': latency_stats(lat), 'node_cpu_s': cpu_s,
            'node_cpu_percent': cpu_percent(node_before, node_after),
            'cpu_ms_per_frame': 1000.0 * cpu_s / answered if answered else float('nan'),
            'node_rss_mib': node_after['rss_mib'], 'node_hwm_mib': node_after['hwm_mib']}


def play_rate(client: Client, bag: Path, streams: Sequence[Stream], rate: float, frames: int,
              wait: float, drain_s: float = 1.5) -> tuple[list[dict], float]:
    """Play ``frames`` frames at ``rate`` into every stream at once; a row per stream.

    CPU is sampled from the first frame published to the end of playback. Returns the rows
    and the monotonic time at which every answer was in (or none came for ``drain_s``).
    """
    for s in streams:
        s.take()
    at_first: dict = {}

    def first() -> None:  # CPU is measured from the first frame published
        at_first.update(nodes=[proc_sample(s.node.pid) for s in streams],
                        bench=proc_sample())
    players = [client.player(bag, rate, 0.0, frames, [IMAGE_TOPIC], wait,
                             on_first=first if i == 0 else None, remap=s.remap)
               for i, s in enumerate(streams)]
    # The bench process holds large arrays from the earlier sections; a garbage collection
    # pass in the middle of playback would make the player publish frames in bursts and
    # measure the bench, not the node.
    gc.collect()
    gc.disable()
    try:
        if len(players) == 1:
            players[0][0].play()
        else:
            for player, _, _ in players:
                player.start()
            for player, _, _ in players:
                player.wait_done()
    finally:
        gc.enable()
    after = [proc_sample(s.node.pid) for s in streams]
    after_self = proc_sample()
    before = at_first.get('nodes', after)
    sent = [rec[IMAGE_TOPIC].sent for _, rec, _ in players]
    last, counts = time.monotonic(), None
    while time.monotonic() - last < drain_s:
        now = [s.count() for s in streams]
        if now != counts:
            counts, last = now, time.monotonic()
        if all(c >= len(x) for c, x in zip(now, sent)):
            break
        time.sleep(0.02)
    drained = time.monotonic()
    for player, _, originals in players:
        Client.close_player(player, originals)
    rows = []
    for s, x, b, a in zip(streams, sent, before, after):
        row = stream_row(rate, x, s.take(), b, a)
        row['namespace'] = s.namespace or '/'
        row['bench_cpu_percent'] = cpu_percent(at_first.get('bench', after_self), after_self)
        rows.append(row)
    return rows, drained


def add_node_counts(client: Client, streams: Sequence[Stream], rows: Sequence[dict],
                    drained: float) -> None:
    """Add each node's ``/diagnostics`` counter deltas since the previous call to its row."""
    for s, row in zip(streams, rows):
        after = client.diagnostics_after(drained, s.diag_name)
        row['node_counts'] = {k: _delta(after, s.diag_before, k) for k in
                              ('frames_in', 'processed', 'dropped', 'rejected')}
        fin = row['node_counts']['frames_in']
        row['dds_lost'] = None if fin is None else row['published'] - fin
        s.diag_before = after


def _log_row(log: Callable, row: dict, what: str) -> None:
    lt = row['latency']
    log(f'ros e2e {what} {row["namespace"]} {row["rate_hz"]:5.1f} Hz: published '
        f'{row["published"]:4d} (at {row["publish_hz"]:.1f} Hz), answered {row["answered"]:4d} '
        f'({row["answered_percent"]:.1f}%), drops {row["drops"]:3d} (DDS {row["dds_lost"]}, '
        f'node {row["node_counts"]["dropped"]}), latency p50 {lt["p50_ms"]:.1f} p95 '
        f'{lt["p95_ms"]:.1f} max {lt["max_ms"]:.1f} ms, node CPU {row["node_cpu_percent"]:.0f}%'
        f' ({row["cpu_ms_per_frame"]:.1f} ms/frame), RSS {row["node_rss_mib"]:.0f} MiB')


def _frames(rate: float, seconds: float, min_frames: int, bag_frames: int) -> int:
    return int(min(bag_frames, max(min_frames, round(rate * seconds))))


def _warm_up(client: Client, bag: Path, streams: Sequence[Stream], rate: float, frames: int,
             log: Callable) -> None:
    """Play a few frames (first-frame costs, discovery), then note the node counters."""
    warm, drained = play_rate(client, bag, streams, rate, frames, 20.0)
    log('ros e2e warm-up: ' + ', '.join(f'{r["namespace"]} {r["published"]} frames, '
                                        f'{r["answered"]} answered' for r in warm))
    for s in streams:
        s.diag_before = client.diagnostics_after(drained, s.diag_name)


def next_probe(rows: Sequence[dict], step: float = 5.0) -> float | None:
    """Return a rate between the highest drop-free and the lowest dropping one, or None."""
    ordered = sorted(rows, key=lambda r: r['rate_hz'])
    lo = summarise_rates(ordered)['max_sustained_hz']
    hi = next((r['rate_hz'] for r in ordered if r['rate_hz'] > lo and r['drops'] > 0), None)
    if not lo or hi is None:
        return None
    mid = round((lo + hi) / 2 / step) * step
    return float(mid) if lo < mid < hi else None


# ------------------------------------------------------------------------------ recognition
def bench_recognition_e2e(out_dir: str | Path, rates: Sequence[float] = DEFAULT_RATES,
                          seconds: float = PLAY_SECONDS, min_frames: int = 30,
                          warmup_frames: int = 20, domain_id: int = 44,
                          probe_steps: int = 1, torch_rates: Sequence[float] = (),
                          sequence_rates: Sequence[float] = (),
                          events_rates: Sequence[float] = (),
                          single_rates: Sequence[float] = (),
                          startup: bool = True, stop_drop_fraction: float | None = None,
                          inputs: dict | None = None, log: Callable = print) -> dict:
    """Play the day_right bag into one ``recognition_node`` at each rate.

    Each rate plays ``max(min_frames, rate * seconds)`` frames (at most the bag's) after a
    warm-up of ``warmup_frames`` at the first rate. With ``stop_drop_fraction``, rising
    rates stop once more than that share of the frames is lost. Then up to ``probe_steps``
    rates between
    the highest drop-free rate and the lowest dropping one are tried. ``startup`` first
    starts a node with an empty model cache (cold) and the measured node with that cache
    (warm). ``torch_rates`` then replays those rates into a node with ``runtime:=torch``
    (the before figures), ``sequence_rates`` into one with sequence matching
    (``sequence_length`` :data:`SEQUENCE_LENGTH`), ``events_rates`` into one with
    ``executor:=events``, ``single_rates`` into one with the single-frame decision rule
    (``sequence_length:=0``; the measured node runs the default rule, sequences).
    """
    out_dir = Path(out_dir).resolve()
    inputs = inputs or prepare_inputs(out_dir, log=log)
    bag = Path(inputs['bag'])
    bag_frames = int(inputs['bag_frames'])
    cache = out_dir / 'node_model_cache'
    client = Client(domain_id)
    client.watch_diagnostics()
    result: dict = {'settings': 'config/default.yaml (defaults: runtime auto, num_threads 0 '
                    '= all cores, all maps until a mask arrives)', 'inputs': inputs,
                    'rates': [], 'torch_rates': [], 'sequence_rates': [], 'events_rates': [],
                    'single_rates': [], 'seconds_per_rate': float(seconds)}
    nodes: list[NodeProcess] = []
    try:
        if startup:
            shutil.rmtree(cache, ignore_errors=True)
            t0 = time.monotonic()
            cold = start_recognition_node(out_dir, inputs['db'], domain_id, cache_dir=cache,
                                          name='recognition_node_cold')
            nodes.append(cold)
            result['startup_cold_s'] = wait_ready(cold, t0)
            cold.stop()
            nodes.remove(cold)
            log(f'ros e2e start-up with a cold model cache: {result["startup_cold_s"]:.2f} s')
        result['startup_cache'] = 'warm' if cache.is_dir() else 'cold'
        t0 = time.monotonic()
        node = start_recognition_node(out_dir, inputs['db'], domain_id, cache_dir=cache)
        nodes.append(node)
        result['node'] = ' '.join(node.args)
        result['startup_s'] = wait_ready(node, t0)
        result['full_speed_s'] = wait_full_speed(node, t0)
        result['node_idle'] = proc_sample(node.pid)
        log(f'ros e2e start-up with a {result["startup_cache"]} model cache: '
            f'{result["startup_s"]:.2f} s')
        stream = Stream(client, node)
        if not client.wait_publisher(stream.match_topic):
            raise RuntimeError('recognition_node publishes no place_match')
        _warm_up(client, bag, [stream], float(rates[0]), warmup_frames, log)

        def run(rate: float) -> dict:
            rows, drained = play_rate(client, bag, [stream], rate,
                                      _frames(rate, seconds, min_frames, bag_frames), 5.0)
            add_node_counts(client, [stream], rows, drained)
            _log_row(log, rows[0], stream.name)
            return rows[0]

        for rate in rates:
            row = run(float(rate))
            result['rates'].append(row)
            if (stop_drop_fraction is not None and row['published']
                    and row['drops'] / row['published'] > stop_drop_fraction):
                log(f'ros e2e: saturated at {rate} Hz, higher rates not tried')
                break
        for _ in range(int(probe_steps)):
            probe = next_probe(result['rates'])
            if probe is None:
                break
            row = run(probe)
            row['probe'] = True
            result['rates'].append(row)
        variants = {'torch': (['runtime:=torch'], torch_rates),
                    'sequence': ([f'sequence_length:={SEQUENCE_LENGTH}'], sequence_rates),
                    'events': (['executor:=events'], events_rates),
                    'single': (['sequence_length:=0'], single_rates)}
        for variant, (params, variant_rates) in variants.items():
            if not variant_rates:
                continue
            node.stop()
            nodes.remove(node)
            t0 = time.monotonic()
            node = start_recognition_node(out_dir, inputs['db'], domain_id, params=params,
                                          cache_dir=cache, name=f'recognition_{variant}')
            nodes.append(node)
            result[f'{variant}_startup_s'] = wait_ready(node, t0)
            wait_full_speed(node, t0)
            stream.node, stream.name = node, f'recognition_{variant}'
            _warm_up(client, bag, [stream], float(variant_rates[0]), warmup_frames, log)
            result[f'{variant}_rates'] = [run(float(rate)) for rate in variant_rates]
    finally:
        result['node_exit_codes'] = [n.stop() for n in nodes]
        client.close()
    result['rates'].sort(key=lambda r: r['rate_hz'])
    result.update(summarise_rates(result['rates']))
    return result


def bench_two_nodes(out_dir: str | Path, rate: float = TWO_NODES_HZ,
                    seconds: float = PLAY_SECONDS, min_frames: int = 30,
                    warmup_frames: int = 20, domain_id: int = 44,
                    namespaces: Sequence[str] = ('/cam0', '/cam1'), params: Sequence[str] = (),
                    inputs: dict | None = None, log: Callable = print) -> dict:
    """Two cameras: a ``recognition_node`` per namespace, a player each, at ``rate`` Hz.

    ``params`` are ``name:=value`` overrides of both nodes.
    """
    out_dir = Path(out_dir).resolve()
    inputs = inputs or prepare_inputs(out_dir, log=log)
    bag = Path(inputs['bag'])
    client = Client(domain_id)
    client.watch_diagnostics()
    result: dict = {'rate_hz': float(rate), 'namespaces': list(namespaces), 'inputs': inputs,
                    'seconds': float(seconds), 'params': list(params)}
    nodes: list[NodeProcess] = []
    try:
        t0 = time.monotonic()
        for ns in namespaces:
            nodes.append(start_recognition_node(
                out_dir, inputs['db'], domain_id, namespace=ns, params=params,
                name=f'recognition_node_{ns.strip("/")}', cache_dir=out_dir / 'node_model_cache'))
        result['startup_s'] = [wait_ready(n, t0) for n in nodes]
        result['full_speed_s'] = [wait_full_speed(n, t0) for n in nodes]
        streams = [Stream(client, n, ns, f'recognition_node_{ns.strip("/")}')
                   for n, ns in zip(nodes, namespaces)]
        for s in streams:
            if not client.wait_publisher(s.match_topic):
                raise RuntimeError(f'no place_match publisher on {s.match_topic}')
        _warm_up(client, bag, streams, float(rate), warmup_frames, log)
        rows, drained = play_rate(client, bag, streams, float(rate),
                                  _frames(rate, seconds, min_frames, int(inputs['bag_frames'])),
                                  5.0)
        add_node_counts(client, streams, rows, drained)
        for row in rows:
            _log_row(log, row, 'two nodes')
        result['streams'] = rows
    finally:
        result['node_exit_codes'] = [n.stop() for n in nodes]
        client.close()
    return result


def summarise_rates(rows: Sequence[dict], target_hz: float = TARGET_HZ) -> dict:
    """Highest rate with zero drops (all lower rates also drop-free) and its latencies.

    ``max_rate_1pct_drops_hz`` is the same with at most 1% of the frames dropped;
    ``target_rate_*`` are the figures at ``target_hz``.
    """
    best = None
    for row in sorted(rows, key=lambda r: r['rate_hz']):
        if row['drops'] != 0 or row['published'] == 0:
            break
        best = row
    at_target = next((r for r in rows if r['rate_hz'] == target_hz), None)
    near = None  # the same with up to 1% of the frames dropped (scheduling noise)
    for row in sorted(rows, key=lambda r: r['rate_hz']):
        if row['published'] == 0 or row['drops'] > 0.01 * row['published']:
            break
        near = row
    return {'max_sustained_hz': best['rate_hz'] if best else 0.0,
            'max_rate_1pct_drops_hz': near['rate_hz'] if near else 0.0,
            'sustained_latency': best['latency'] if best else None,
            'target_rate_latency': at_target['latency'] if at_target else None,
            'target_rate_drops': at_target['drops'] if at_target else None,
            'target_rate_row': at_target}


# ------------------------------------------------------------------------------ calibration
def bench_calibration_e2e(out_dir: str | Path, runs: int = 3, num_pairs: int = 50,
                          rate: float = 10.0, domain_id: int = 44, timeout: float = 60.0,
                          inputs: dict | None = None, log: Callable = print) -> dict:
    """Time ``calibration_node`` from the publication of the last pair to the mask arriving.

    Each run plays ``num_pairs`` frames (image + pose, stride 1) at ``rate`` Hz; the first
    run uses the node's auto start, later ones call ``~/recalibrate`` first. If the node
    lost a frame and is still short of pairs, further pairs are published one at a time
    and the latency is taken from the last one published.
    """
    out_dir = Path(out_dir).resolve()
    inputs = inputs or prepare_inputs(out_dir, log=log)
    bag = Path(inputs['bag'])
    frames = int(inputs['bag_frames'])
    if num_pairs + 5 > frames:
        raise ValueError(f'num_pairs {num_pairs} needs a bag of more than {num_pairs + 5} '
                         f'frames ({frames})')
    # `-p` overrides are wildcard rules, which the node's own section of default.yaml beats:
    # the bench's settings go in a second parameter file (later files win).
    params = (out_dir / 'bench_calibration_params.yaml').resolve()
    params.write_text(json.dumps({'calibration_node': {'ros__parameters': {
        'reference_db': str(Path(inputs['db']).resolve()), 'stride': 1,
        'num_pairs': int(num_pairs), 'position_source': 'pose', 'position_topic': POSE_TOPIC,
        'mask_file': str((out_dir / 'bench_feature_mask.yaml').resolve()),
        # the mask of an earlier bench run is for this very DB: calibrate anyway
        'reuse_mask_file': False}}}, indent=1))
    client = Client(domain_id)
    node = NodeProcess('calibration_node', [
        '--params-file', str(PARAMS_FILE), '--params-file', str(params),
        '-r', f'image:={IMAGE_TOPIC}'], env={'ROS_DOMAIN_ID': str(domain_id)}, cwd=out_dir,
        log_path=out_dir / 'calibration_node.log')
    result: dict = {'node': ' '.join(node.args), 'num_pairs': int(num_pairs),
                    'rate_hz': float(rate), 'inputs': inputs, 'runs': []}
    try:
        node.wait_for_line(f'collecting {int(num_pairs)} calibration pairs')
        masks: list[tuple[float, object]] = []
        lock = threading.Lock()

        def on_mask(msg: UInt8MultiArray) -> None:
            t = time.monotonic()
            with lock:
                masks.append((t, msg))
        client.node.create_subscription(UInt8MultiArray, '/feature_mask', on_mask, MASK_QOS)
        recalibrate = client.node.create_client(Trigger, '/calibration_node/recalibrate')
        if not recalibrate.wait_for_service(timeout_sec=30.0):
            raise RuntimeError('calibration_node offers no ~/recalibrate')
        for k in range(int(runs)):
            if k > 0:
                future = recalibrate.call_async(Trigger.Request())
                deadline = time.monotonic() + 10.0
                while not future.done() and time.monotonic() < deadline:
                    time.sleep(0.01)
                if not future.done() or not future.result().success:
                    raise RuntimeError('~/recalibrate failed')
            with lock:
                seen = len(masks)
            wall0 = time.time() - time.monotonic()  # monotonic -> wall (for node log times)
            player, rec, originals = client.player(bag, rate, 0.0, num_pairs,
                                                   [IMAGE_TOPIC, POSE_TOPIC], 10.0)
            player.play()
            Client.close_player(player, originals)
            last_pair = max(rec[IMAGE_TOPIC].sent[rec[IMAGE_TOPIC].order[-1]],
                            rec[POSE_TOPIC].sent[rec[POSE_TOPIC].order[-1]])
            extra = 0
            deadline = time.monotonic() + timeout
            while True:
                with lock:
                    got = masks[seen:]
                if got or time.monotonic() > deadline:
                    break
                if time.monotonic() - last_pair > 5.0 and extra < 5:
                    # A pair was lost: publish the next one and time from it.
                    extra += 1
                    p2, rec2, orig2 = client.player(bag, 0.0, float(num_pairs + extra - 1), 1,
                                                    [IMAGE_TOPIC, POSE_TOPIC], 10.0)
                    p2.play()
                    Client.close_player(p2, orig2)
                    last_pair = max(max(r.sent.values()) for r in rec2.values())
                time.sleep(0.005)
            if not got:
                result['runs'].append({'run': k, 'error': f'no mask within {timeout:.0f} s',
                                       'extra_pairs': extra})
                log(f'calibration node run {k}: no mask within {timeout:.0f} s')
                continue
            t_mask, msg = got[0]
            mask = msg_to_mask(msg)
            row = {'run': k, 'last_pair_to_mask_ms': (t_mask - last_pair) * 1e3,
                   'extra_pairs': extra, 'kept': int(mask.kept.size),
                   'num_maps': int(mask.num_maps)}
            # Split from the node's log times (wall clock; millisecond-level accuracy).
            since = wall0 + last_pair - 1.0
            for _ in range(40):  # the node's log lines may trail the mask a little
                described = [t for t in node.log_times(rf'calibration pair {num_pairs}/')
                             if t > since]
                done = [t for t in node.log_times('calibrated ') if t > since]
                if described and done:
                    break
                time.sleep(0.05)
            if described and done:
                row['node_describe_last_ms'] = (described[0] - (wall0 + last_pair)) * 1e3
                row['node_calibrate_ms'] = (done[0] - described[0]) * 1e3
            result['runs'].append(row)
            log(f'calibration node run {k}: last pair -> mask {row["last_pair_to_mask_ms"]:.1f} '
                f'ms (extra pairs {extra}), kept {row["kept"]}/{row["num_maps"]}'
                + (f'; from node log: last frame described after '
                   f'{row["node_describe_last_ms"]:.1f} ms, calibration + mask write '
                   f'{row["node_calibrate_ms"]:.1f} ms' if 'node_calibrate_ms' in row else ''))
    finally:
        result['node_exit_code'] = node.stop()
        client.close()
    ok = [r['last_pair_to_mask_ms'] for r in result['runs'] if 'last_pair_to_mask_ms' in r]
    if ok:
        a = np.asarray(ok)
        result['last_pair_to_mask'] = {'median_ms': float(np.median(a)), 'min_ms': float(a.min()),
                                       'max_ms': float(a.max()), 'runs': int(a.size)}
    return result
