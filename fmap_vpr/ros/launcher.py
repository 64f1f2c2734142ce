"""Starting our nodes the way a launch file would: as processes, or in this process.

There is no ros2 launch on PyPI. :class:`NodeProcess` runs one node executable (the console
script, else ``python -m``) with ROS arguments and collects its log line by line;
:class:`NodeLauncher` starts the calibration and recognition nodes with the same parameters
either in-process (on a caller's executor) or as processes. The replay experiment, the
end-to-end benchmarks and the process tests all start nodes through here.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.node import Node
from rclpy.parameter import Parameter

from fmap_vpr.errors import FmapVprError
from fmap_vpr.ros.calibration_node import CalibrationNode
from fmap_vpr.ros.mapping_node import MappingNode
from fmap_vpr.ros.recognition_node import RecognitionNode

#: Node kinds this package provides: console script name -> module and class.
NODE_MODULES = {'calibration_node': 'fmap_vpr.ros.calibration_node',
                'recognition_node': 'fmap_vpr.ros.recognition_node',
                'mapping_node': 'fmap_vpr.ros.mapping_node'}
NODE_CLASSES: dict[str, Callable[..., Node]] = {'calibration_node': CalibrationNode,
                                               'recognition_node': RecognitionNode,
                                               'mapping_node': MappingNode}
#: Log line layout of node processes: the time is parsed by :meth:`NodeProcess.log_times`.
LOG_FORMAT = '[{severity}] [{time}] [{name}]: {message}'


def node_command(name: str) -> list[str]:
    """Command line of node ``name``: the installed console script, else ``python -m``."""
    if name not in NODE_MODULES:
        raise FmapVprError(f'unknown node {name!r} (one of {", ".join(NODE_MODULES)})')
    script = Path(sys.executable).with_name(name)
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, '-m', NODE_MODULES[name]]


def _ros_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _is_set(value: Any) -> bool:
    return value is not None and not (isinstance(value, (list, tuple)) and not value)


def parameter_arguments(params: Mapping[str, Any]) -> list[str]:
    """``-p name:=value`` arguments for ``params`` (None and empty lists are left unset)."""
    out: list[str] = []
    for name, value in params.items():
        if _is_set(value):
            text = yaml.safe_dump(_ros_value(value), default_flow_style=True).strip()
            out += ['-p', f'{name}:={text.removesuffix("...").strip()}']
    return out


def parameter_overrides(params: Mapping[str, Any]) -> list[Parameter]:
    """Return ``params`` as ``parameter_overrides`` of an in-process node."""
    return [Parameter(name, value=_ros_value(value)) for name, value in params.items()
            if _is_set(value)]


class NodeProcess:
    """A node (or any command) in a subprocess; its output is collected line by line.

    ``ros_args`` follow ``--ros-args`` (``-p``, ``-r``, ``--params-file``). The environment
    is this process's plus ``env``; unbuffered logs in :data:`LOG_FORMAT`; DDS stays on
    loopback unless the caller says otherwise; ``unset`` names variables to remove. With
    ``log_path`` the output is also written to that file. ``command`` replaces the node
    executable (any program, e.g. a probe script).
    """

    def __init__(self, name: str, ros_args: Sequence[str] = (), *,
                 env: Mapping[str, str] | None = None, unset: Sequence[str] = (),
                 cwd: str | Path | None = None, log_path: str | Path | None = None,
                 command: Sequence[str] | None = None) -> None:
        environ = {k: v for k, v in os.environ.items() if k not in unset}
        environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        environ.update(PYTHONUNBUFFERED='1', RCUTILS_LOGGING_BUFFERED_STREAM='0',
                       RCUTILS_CONSOLE_OUTPUT_FORMAT=LOG_FORMAT)
        environ.update(env or {})
        base = list(command) if command is not None else node_command(name)
        self.args = base + (['--ros-args', *ros_args] if ros_args else [])
        self.proc = subprocess.Popen(self.args, cwd=cwd, env=environ, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.pid = self.proc.pid
        self.lines: list[tuple[float, str]] = []     # (time.time() when read, line)
        self._lock = threading.Condition()
        self._log = open(log_path, 'w', encoding='utf-8') if log_path else None  # noqa: SIM115
        self._reader = threading.Thread(target=self._read, name=f'{name}_log', daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append((time.time(), line))
                self._lock.notify_all()
            if self._log is not None:
                self._log.write(line)
                self._log.flush()
        with self._lock:
            self._lock.notify_all()

    def _has(self, text: str) -> bool:
        return any(text in line for _, line in self.lines)

    def wait_for_line(self, text: str, timeout: float = 120.0) -> str:
        """Wait until a line contains ``text`` and return it.

        Raises :class:`FmapVprError` with the node's output when it exits first or the
        timeout passes, naming what was waited for.
        """
        deadline = time.monotonic() + timeout
        with self._lock:
            while not self._has(text):
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    break
                self._lock.wait(min(left, 0.5))
            for _, line in self.lines:
                if text in line:
                    return line
        raise FmapVprError(f'{self.args[0]}: waited {timeout:.0f} s for a log line with '
                           f'{text!r}; exit code {self.proc.poll()}; output:\n'
                           + self.output[-4000:])

    @property
    def output(self) -> str:
        """Everything the process printed so far."""
        with self._lock:
            return ''.join(line for _, line in self.lines)

    def log_times(self, pattern: str) -> list[float]:
        """ROS log times (s, wall clock) of the lines whose message matches ``pattern``."""
        rx = re.compile(r'\[(\d+\.\d+)\] \[[^\]]*\]: ' + pattern)
        with self._lock:
            return [float(m.group(1)) for _, line in self.lines if (m := rx.search(line))]

    def running(self) -> bool:
        """Whether the process has not exited yet."""
        return self.proc.poll() is None

    def send_signal(self, sig: int) -> None:
        """Send ``sig`` to the process (if it still runs)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def wait(self, timeout: float = 30.0) -> int:
        """Wait for the process to exit and its output to be read; return the exit code."""
        code = self.proc.wait(timeout)
        self._reader.join(timeout)
        if self._log is not None:
            self._log.close()
            self._log = None
        return code

    def stop(self, timeout: float = 15.0) -> int | None:
        """SIGINT the process (a clean node shutdown), kill it if it hangs; return its code."""
        self.send_signal(signal.SIGINT)
        try:
            return self.wait(timeout)
        except subprocess.TimeoutExpired:
            return self.kill_hung()

    def kill_hung(self) -> int:
        """Kill a process that did not stop; its threads' stacks go to its output first.

        Our nodes print every thread's stack on SIGUSR1 (:func:`fmap_vpr.ros.startup.run_node`),
        so the output says where a hung shutdown waited.
        """
        self.send_signal(signal.SIGUSR1)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(2.0)
        self.proc.kill()
        return self.wait(5.0)


class NodeLauncher:
    """Start calibration / recognition nodes in this process or as processes, alike.

    In-process nodes are created on ``context`` and added to ``executor``; processes get the
    same parameters as ``-p`` arguments. :meth:`close` stops every node it started.
    """

    def __init__(self, context: Context, executor: Executor, processes: bool = False,
                 log_dir: str | Path | None = None) -> None:
        self.context = context
        self.executor = executor
        self.processes = processes
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.nodes: list[Node] = []
        self.procs: list[NodeProcess] = []

    def start(self, kind: str, namespace: str, params: Mapping[str, Any],
              remaps: Sequence[str] = ()) -> Node | NodeProcess:
        """Start node ``kind`` in ``namespace`` with ``params`` and ``remaps`` (``a:=b``)."""
        remap_args = [arg for remap in remaps for arg in ('-r', remap)]
        if self.processes:
            log = None
            if self.log_dir is not None:
                self.log_dir.mkdir(parents=True, exist_ok=True)
                log = self.log_dir / f'{namespace.strip("/") or "root"}_{kind}.log'
            proc = NodeProcess(kind, ['-r', f'__ns:={namespace}', *remap_args,
                                      *parameter_arguments(params)], log_path=log)
            self.procs.append(proc)
            return proc
        node_class = NODE_CLASSES.get(kind)
        if node_class is None:
            raise FmapVprError(f'unknown node {kind!r} (one of {", ".join(NODE_MODULES)})')
        node = node_class(context=self.context, namespace=namespace,
                          parameter_overrides=parameter_overrides(params),
                          cli_args=['--ros-args', *remap_args] if remap_args else None)
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def check_alive(self) -> None:
        """Raise :class:`FmapVprError` (with its output) if a node process has exited."""
        for proc in self.procs:
            if not proc.running():
                raise FmapVprError(f'node process {" ".join(proc.args[:3])} exited with code '
                                   f'{proc.proc.returncode}:\n{proc.output[-3000:]}')

    def close(self) -> None:
        """Stop node processes (SIGINT) and destroy in-process nodes."""
        for proc in self.procs:
            proc.stop()
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.procs.clear()
        self.nodes.clear()
