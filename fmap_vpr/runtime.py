"""Where the network runs: torch eager (the reference, and the GPU path) or OpenVINO on CPU.

Both run the same :class:`~fmap_vpr.descriptor_net.DescriptorNet`: a uint8 (N, H, W, 3)
RGB batch, already cropped and resized, is normalised, run through the backbone up to one
layer and pooled into (N, C, V) descriptors (V = 5, the paper's, or a finer pooling:
:class:`~fmap_vpr.pooling.Pooling`), all inside the graph. OpenVINO compiles
that graph from our own torch modules (nothing is downloaded), in f32 (set explicitly: no
silent bf16 / f16), and caches the converted model per backbone / layer / pooling / weights /
version
(:func:`compiled_model_key`) so a node starts quickly: from a cached model it needs no torch
at all (:meth:`OpenVINORuntime.from_cache`).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from fmap_vpr import __version__
from fmap_vpr.backbones import Normalisation
from fmap_vpr.backbones.weights import sha256_prefix
from fmap_vpr.errors import FmapVprError

if TYPE_CHECKING:
    import torch

    from fmap_vpr.backbones.nets.base import Backbone
    from fmap_vpr.descriptor_net import DescriptorNet

#: Runtime names: ``auto`` picks OpenVINO on CPU when it is installed, else torch.
RUNTIMES = ('auto', 'openvino', 'torch')
#: Where compiled models are cached (default ``~/.cache/fmap_vpr``).
CACHE_DIR_ENV = 'FMAP_VPR_CACHE_DIR'


def openvino_available() -> bool:
    """Whether the ``openvino`` package is installed (it is optional)."""
    return importlib.util.find_spec('openvino') is not None


def device_type(device: str | torch.device) -> str:
    """Return ``'cpu'``, ``'cuda'``, ... of a torch device or its name (no torch needed)."""
    return getattr(device, 'type', None) or str(device).split(':')[0]


def resolve_runtime(name: str, device: str | torch.device) -> str:
    """Return the runtime ``name`` stands for on ``device`` (``auto``: openvino or torch)."""
    if name not in RUNTIMES:
        raise FmapVprError(f'runtime must be one of {", ".join(RUNTIMES)}, got {name!r}')
    if name == 'auto':
        return 'openvino' if device_type(device) == 'cpu' and openvino_available() else 'torch'
    if name == 'openvino':
        if device_type(device) != 'cpu':
            raise FmapVprError(f'the openvino runtime runs on the CPU, not {device}')
        if not openvino_available():
            raise FmapVprError('runtime openvino: the openvino package is not installed '
                               '(pip install openvino, see requirements-nodeps.txt), or use '
                               'runtime torch')
    return name


def cache_dir() -> Path:
    """Return the cache folder (``$FMAP_VPR_CACHE_DIR``, default ~/.cache/fmap_vpr)."""
    root = os.environ.get(CACHE_DIR_ENV)
    return Path(root).expanduser() if root else Path.home() / '.cache' / 'fmap_vpr'


class Runtime(Protocol):
    """Runs a :class:`DescriptorNet` on uint8 batches."""

    name: str

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        """Return pooled descriptors (N, C, V) float32 of a uint8 (N, H, W, 3) batch."""

    def run(self, batch: np.ndarray) -> list[np.ndarray]:
        """Return every output of the graph: pooled, then local descriptors when it has them."""


class TorchRuntime:
    """Torch eager: the reference implementation (CPU or GPU)."""

    name = 'torch'

    def __init__(self, net: DescriptorNet, device: str | torch.device) -> None:
        self.net = net.eval().to(device)
        self.device = device

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        """Return pooled descriptors (N, C, V) float32 of a uint8 (N, H, W, 3) batch."""
        return self.run(batch)[0]

    def run(self, batch: np.ndarray) -> list[np.ndarray]:
        """Return every output of the graph: pooled, then local descriptors when it has them."""
        import torch

        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(batch)).to(self.device)
            out = self.net(x)
            parts = out if isinstance(out, tuple) else (out,)
            return [p.float().cpu().numpy() for p in parts]


@contextlib.contextmanager
def _no_telemetry() -> Iterator[None]:
    """Keep OpenVINO's model converter from reporting usage over the network.

    It does so (when its optional telemetry package is installed) unless it believes it
    runs in CI: nothing here may use the network.
    """
    old = os.environ.get('CI')
    os.environ['CI'] = 'true'
    try:
        yield
    finally:
        if old is None:
            os.environ.pop('CI', None)
        else:
            os.environ['CI'] = old


class OpenVINORuntime:
    """OpenVINO on the CPU: the same graph compiled in f32, one latency-oriented stream.

    A single frame (what ``describe_one`` and the nodes run) goes through a graph compiled
    for batch 1, a static shape (about 10% faster here than the same network with a dynamic
    batch); larger batches through a dynamic-batch graph, compiled at the first of them.
    """

    name = 'openvino'

    def __init__(self, net: DescriptorNet | None, input_size: tuple[int, int], key: dict[str, Any],
                 threads: int, cache: Path | None = None) -> None:
        """Compile ``net`` for ``threads`` CPU threads, through the cache.

        With ``net=None`` the cached model of ``key`` must be there (:meth:`from_cache`).
        """
        import openvino as ov  # optional dependency: only this runtime needs it
        import openvino.properties as props
        import openvino.properties.hint as hints

        self.threads = int(threads)
        self.cache = cache_dir() if cache is None else cache
        self._core = ov.Core()
        self._model = self._converted(ov, self._core, net, input_size, key)
        self._what = f'{key["backbone"]}/{key["layer"]}'
        #: Outputs of the graph: 2 with the local descriptors (``key['local_layer']``).
        self.outputs = len(self._model.outputs)
        want = 2 if key.get('local_layer') else 1
        if self.outputs != want:
            raise FmapVprError(f'the OpenVINO graph of {self._what} has {self.outputs} '
                               f'outputs, its key asks for {want} (local layer '
                               f'{key.get("local_layer")}): clear {self.cache}')
        self._config = {hints.performance_mode: hints.PerformanceMode.LATENCY,
                        hints.inference_precision: ov.Type.f32,
                        props.num_streams: 1,
                        props.inference_num_threads: self.threads,
                        props.cache_dir: str(self.cache / 'openvino' / 'compiled')}
        single = self._model.clone()
        single.reshape([1, *input_size, 3])
        #: The batch-1 graph (static shape); ``compiled_batches`` the dynamic one, once built.
        self.compiled = self._compile(single)
        self.request = self.compiled.create_infer_request()
        self.compiled_batches: Any = None
        self._batch_request: Any = None

    def _compile(self, model: Any) -> Any:
        try:
            return self._core.compile_model(model, 'CPU', self._config)
        except RuntimeError as exc:
            raise FmapVprError(f'OpenVINO cannot compile {self._what}: {exc}') from exc

    @classmethod
    def from_cache(cls, key: dict[str, Any], input_size: tuple[int, int], threads: int,
                   cache: Path | None = None) -> OpenVINORuntime | None:
        """Return the runtime of the cached model of ``key``; None if it is not cached.

        Needs no torch model and no torch: what a node starting on a warm cache runs.
        """
        try:
            return cls(None, input_size, key, threads, cache)
        except _NotCached:
            return None  # not there, or damaged: the caller builds the network

    def _converted(self, ov: Any, core: Any, net: DescriptorNet | None,
                   input_size: tuple[int, int], key: dict[str, Any]) -> Any:
        """Return the converted model: from the cache, or converted now and cached."""
        xml = model_cache_path(key, self.cache)
        folder = xml.parent
        if xml.is_file() and xml.with_suffix('.bin').is_file():
            try:
                return core.read_model(str(xml))
            except RuntimeError:
                pass  # a damaged cache entry: convert again
        if net is None:
            raise _NotCached(xml)
        import torch

        h, w = input_size
        example = torch.zeros((1, h, w, 3), dtype=torch.uint8)
        with _no_telemetry(), torch.no_grad(), warnings.catch_warnings():
            # The map sizes are constants of the traced graph (fixed input size): fine.
            warnings.simplefilter('ignore', torch.jit.TracerWarning)
            warnings.simplefilter('ignore', DeprecationWarning)  # torch.jit.trace, used inside
            model = ov.convert_model(net.eval(), example_input=example,
                                     input=[(ov.PartialShape([-1, h, w, 3]), ov.Type.u8)])
        folder.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix='.convert-', dir=folder))
        try:  # write beside, then rename both files: a crash never leaves half a model
            ov.save_model(model, str(tmp / xml.name), compress_to_fp16=False)
            os.replace(tmp / xml.with_suffix('.bin').name, xml.with_suffix('.bin'))
            os.replace(tmp / xml.name, xml)
        except OSError:
            return model  # an unwritable cache only costs the next start the conversion
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        # Every start runs the saved model: the first gives the same bits as later ones.
        return core.read_model(str(xml))

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        """Return pooled descriptors (N, C, V) float32 of a uint8 (N, H, W, 3) batch."""
        return self.run(batch)[0]

    def run(self, batch: np.ndarray) -> list[np.ndarray]:
        """Return every output of the graph: pooled, then local descriptors when it has them."""
        request = self.request
        if len(batch) != 1:
            if self._batch_request is None:
                self.compiled_batches = self._compile(self._model)
                self._batch_request = self.compiled_batches.create_infer_request()
            request = self._batch_request
        result = request.infer({0: np.ascontiguousarray(batch)}, share_inputs=True)
        return [np.array(result[i], dtype=np.float32) for i in range(self.outputs)]


class _NotCached(Exception):
    """The compiled-model cache has no usable entry (and there is no network to convert)."""


def model_cache_path(key: dict[str, Any], cache: Path | None = None) -> Path:
    """Return where the converted model of ``key`` is (or would be) cached (``.xml``)."""
    root = cache_dir() if cache is None else cache
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]
    return root / 'openvino' / 'models' / f'{key["backbone"]}-{digest}.xml'


def _distribution_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def compiled_model_key(backbone: str, layer: str, overlap: bool, input_size: tuple[int, int],
                       weights: str, normalisation: Normalisation,
                       zeroed: list[float] | None = None,
                       pooling: str = 'pool5', local_layer: str | None = None
                       ) -> dict[str, Any]:
    """Return what identifies a converted model: network, weights, graph, versions.

    ``weights`` is :func:`model_fingerprint`; ``zeroed`` the keep-vector of Filter Early,
    Match Late (None: nothing zeroed); ``pooling`` the pooling's name
    (:attr:`fmap_vpr.pooling.Pooling.name`). The normalisation enters as the graph holds it
    (float32 mean and std). ``local_layer``: the graph's second output, that layer's local
    descriptors (recorded only when given, so a one-output graph keeps its key). Versions
    are the installed distributions', read without importing them.
    """
    mean_f32 = [float(v) for v in np.asarray(normalisation.mean, np.float32).ravel()]
    std_f32 = [float(v) for v in np.asarray(normalisation.std, np.float32).ravel()]
    local = {'local_layer': str(local_layer)} if local_layer else {}
    return {'backbone': backbone, 'layer': layer, 'overlap': bool(overlap), **local,
            'pooling': str(pooling), 'input_size': list(input_size), 'weights': weights,
            'zeroed': zeroed,
            'normalisation': [normalisation.channel_order == 'BGR', float(normalisation.scale),
                              mean_f32, std_f32],
            'openvino': _distribution_version('openvino'),
            'torch': _distribution_version('torch'), 'fmap_vpr': __version__}


def model_fingerprint(model: Backbone) -> str:
    """Return what identifies the weights: the file's hash, else the parameters' hash."""
    if model.weights_path is not None:
        return sha256_prefix(Path(model.weights_path), 64)
    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().numpy().tobytes())
    return digest.hexdigest()


def make_runtime(name: str, net: DescriptorNet, device: str | torch.device,
                 input_size: tuple[int, int], threads: int) -> Runtime:
    """Build runtime ``name`` (resolved with :func:`resolve_runtime`) for ``net``."""
    if resolve_runtime(name, device) == 'torch':
        return TorchRuntime(net, device)
    keep: torch.Tensor | None = getattr(net.model, 'zeroed_maps_keep', None)
    zeroed = keep.flatten().tolist() if keep is not None else None
    key = compiled_model_key(net.model.spec.name, net.layer, net.overlap, input_size,
                             model_fingerprint(net.model), net.normalisation, zeroed,
                             net.pooling.name, net.local_layer)
    return OpenVINORuntime(net, input_size, key, threads)
