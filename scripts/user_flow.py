"""What a user types, run for real and written down: ``fmap-vpr`` commands, the two nodes as
separate processes with ``--params-file config/<file>``, ``fmap-vpr echo`` and ``fmap-vpr play``.

Used by the per-config end-to-end tests (test/test_configs_e2e.py) and by
``make demo DATASET=st_lucia_layout``. :class:`UserFlow` keeps a transcript: every command
line as a user would type it, what it printed, and the nodes' lines that matter (ready,
pairs, rejections, the calibration, the mask, stalls). Waits are on log lines, with
generous deadlines, and say what they waited for.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import rclpy
from rclpy.context import Context

from fmap_vpr.cli import main as fmap_vpr_main
from fmap_vpr.errors import FmapVprError
from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.ros.launcher import NodeProcess
from fmap_vpr.ros.player import BagPlayer

REPO = Path(__file__).resolve().parents[1]
#: Node log lines worth a transcript (calibration pairs are summarised, not listed).
NOTEWORTHY = re.compile(r'ready:|rejected|calibrated|new feature mask|stalled|cannot start|'
                        r'FATAL|ERROR|Traceback|calibration pair (1|\d*0)/|'
                        r'most recent call first|  File "')  # stacks of a hung process


class UserFlow:
    """Runs commands in ``workdir`` (the nodes' working directory, where mask files go)."""

    def __init__(self, workdir: Path, echo: bool = False) -> None:
        self.workdir = Path(workdir).resolve()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.echo = echo
        self.transcript: list[str] = []
        self.processes: dict[str, NodeProcess] = {}
        self.codes: dict[str, int | None] | None = None
        self.t0 = time.monotonic()

    def say(self, line: str) -> None:
        """Add a line to the transcript (and print it when echoing)."""
        self.transcript.append(line)
        if self.echo:
            print(line, flush=True)

    def _short(self, arg: object) -> str:
        text = str(arg)
        for base, name in ((self.workdir, '$W'), (REPO, '.')):
            text = text.replace(str(base), name)
        return text

    def command_line(self, program: str, args: list) -> str:
        """The command as a user types it (paths shortened), with the flow's clock."""
        return (f'[{time.monotonic() - self.t0:6.1f} s] $ '
                + ' '.join([program, *(shlex.quote(self._short(a)) for a in args)]))

    def fmap_vpr(self, *args: object) -> str:
        """Run ``fmap-vpr ARGS`` (the CLI's own main); return what it printed."""
        argv = [str(a) for a in args]
        self.say(self.command_line('fmap-vpr', argv))
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = fmap_vpr_main(argv)
        printed = (out.getvalue() + err.getvalue()).strip()
        for line in printed.splitlines():
            self.say('  ' + self._short(line))
        if code != 0:
            raise FmapVprError(f'fmap-vpr {" ".join(argv)} exited with {code}: {printed}')
        return printed

    def start(self, name: str, program: str, args: list) -> NodeProcess:
        """Start ``program`` as a process: a node, ``fmap-vpr`` or a ``python -m`` module."""
        argv = [str(a) for a in args]
        if program.startswith('python -m '):
            self.say(self.command_line(program, argv) + ' &')
            proc = NodeProcess(name, command=[sys.executable, '-m', program.split()[-1], *argv],
                               cwd=self.workdir)
        elif program == 'fmap-vpr':
            self.say(self.command_line(program, argv) + ' &')
            proc = NodeProcess(name, command=[sys.executable, '-m', 'fmap_vpr.cli', *argv],
                               cwd=self.workdir)
        else:
            self.say(self.command_line(program, argv) + ' &')
            cut = argv.index('--ros-args')
            proc = NodeProcess(program, argv[cut + 1:], cwd=self.workdir)
        self.processes[name] = proc
        return proc

    def wait_for(self, name: str, text: str, timeout: float = 120.0) -> str:
        """Wait for a log line of process ``name`` containing ``text``; return it."""
        line = self.processes[name].wait_for_line(text, timeout)
        self.say(f'[{time.monotonic() - self.t0:6.1f} s] ({name}: {text!r} seen)')
        return line

    def count(self, name: str, pattern: str) -> int:
        """Lines of process ``name`` matching ``pattern`` so far."""
        rx = re.compile(pattern)
        return sum(1 for line in self.processes[name].output.splitlines() if rx.search(line))

    def run(self, name: str, program: str, args: list, timeout: float = 120.0) -> str:
        """Run a process to its end (e.g. ``fmap-vpr play``); return its output."""
        proc = self.start(name, program, args)
        code = proc.wait(timeout)
        for line in proc.output.strip().splitlines():
            self.say('  ' + self._short(line))
        if code != 0:
            raise FmapVprError(f'{program} exited with {code}:\n{proc.output[-3000:]}')
        return proc.output

    def play(self, bag: Path, *options: object, rate: float = 1.0, loop: bool = False,
             topics: list[str] | None = None, wait_for_subscribers: float = 60.0
             ) -> BagPlayer:
        """Start ``fmap-vpr play BAG ...`` in this process, in the background.

        The same player the command runs (:class:`fmap_vpr.ros.player.BagPlayer`), on its
        own context, so that a looping playback can be stopped as Ctrl-C would
        (:meth:`stop_play`).
        """
        argv = ['play', bag, '--rate', rate, *(['--loop'] if loop else []),
                '--wait-for-subscribers', wait_for_subscribers,
                *(['--topics', *topics] if topics else []), *options]
        self.say(self.command_line('fmap-vpr', [str(a) for a in argv]) + ' &   '
                 '# (in the test process: the BagPlayer it runs)')
        apply_shm_profile()
        self._play_context = Context()
        rclpy.init(context=self._play_context)
        self._play_node = rclpy.create_node('fmap_vpr_player', context=self._play_context)
        self._player = BagPlayer(bag, self._play_node, rate=rate, loop=loop, topics=topics,
                                 wait_for_subscribers=wait_for_subscribers)
        return self._player.start()

    def stop_play(self) -> int:
        """Stop the background playback (Ctrl-C); return the messages published."""
        player = getattr(self, '_player', None)
        if player is None:
            return 0
        player.stop()
        sent = player.published
        player.close()
        self._play_node.destroy_node()
        self._play_context.try_shutdown()
        self._player = None
        self.say(f'[{time.monotonic() - self.t0:6.1f} s] (play stopped: {sent} messages '
                 'published)')
        return sent

    def close(self) -> dict[str, int | None]:
        """Stop every process still running (SIGINT); note their lines; return exit codes."""
        if self.codes is not None:
            return self.codes
        self.stop_play()
        for proc in self.processes.values():   # all at once: they shut down in parallel
            proc.send_signal(signal.SIGINT)
        codes = {}
        for name, proc in self.processes.items():
            try:
                codes[name] = proc.wait(30.0)
            except subprocess.TimeoutExpired:
                codes[name] = proc.kill_hung()  # its thread stacks land in its output
        for name, proc in self.processes.items():
            lines = [line.strip() for line in proc.output.splitlines()
                     if NOTEWORTHY.search(line)]
            if lines:
                self.say(f'  [{name}]')
                for line in lines:
                    self.say('    ' + self._short(re.sub(r'^\[(\w+)\] \[[\d.]+\] ', r'[\1] ',
                                                         line)))
        self.say(f'[{time.monotonic() - self.t0:6.1f} s] all stopped (Ctrl-C); exit codes: '
                 f'{codes}')
        self.codes = codes
        return codes

    def __enter__(self) -> UserFlow:
        """Return self."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop every process."""
        with contextlib.suppress(Exception):
            self.close()


def wait_until(condition: object, timeout: float, what: str, poll: float = 0.2) -> None:
    """Wait until ``condition()`` holds; FmapVprError naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise FmapVprError(f'waited {timeout:.0f} s for {what}')
        time.sleep(poll)
