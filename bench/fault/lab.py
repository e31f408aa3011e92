"""The lab's executables, one process group each, with their logs in a work directory."""
from __future__ import annotations

from pathlib import Path
import signal
import subprocess
import time
from typing import Callable, Optional

from common import REPO, forget, killpg, popen, wait_until

PARAMS = REPO / 'config' / 'lab.yaml'
LAB_NODES = ('servo_drive', 'rig', 'accelerometer', 'strain_gauge', 'twin', 'analysis')


class Lab:
    """The lab's executables, one process (group) each, logs in ``workdir``."""

    def __init__(self, bin_dir: Path, params: Path, workdir: Path, env: dict):
        self.bin_dir, self.params, self.workdir, self.env = bin_dir, params, workdir, env
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.started_ns: dict[str, int] = {}
        self._runs: dict[str, int] = {}

    def start(self, name: str, *ros_params: str) -> int:
        """Start executable ``name`` (``-p`` ros_params after the params file); start ns."""
        if self.alive(name):
            raise RuntimeError(f'{name} is already running')
        n = self._runs[name] = self._runs.get(name, 0) + 1
        log = self.workdir / f'{name}.{n}.log'
        args = [str(self.bin_dir / name), '--ros-args', '--params-file', str(self.params)]
        for p in ros_params:
            args += ['-p', p]
        t = time.time_ns()
        with open(log, 'wb') as f:
            self.procs[name] = popen(args, stdout=f, stderr=subprocess.STDOUT, env=self.env)
        self.logs[name] = log
        self.started_ns[name] = t
        return t

    def alive(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def signal(self, name: str, sig: int) -> int:
        """Send ``sig`` to the process group of ``name``; returns the time (ns) just before."""
        t = time.time_ns()
        killpg(self.procs[name], sig)
        return t

    def wait(self, name: str, timeout: float) -> Optional[int]:
        """Exit status within ``timeout`` s, or None (still running)."""
        p = self.procs[name]
        try:
            rc = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        forget(p)
        return rc

    def stop(self, name: str, timeout: float = 10.0) -> Optional[int]:
        """SIGINT, then SIGTERM, then SIGKILL, each bounded; returns the exit status."""
        if name not in self.procs:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0),
                          (signal.SIGKILL, 3.0)):
            if not self.alive(name):
                break
            self.signal(name, sig)
            rc = self.wait(name, wait)
            if rc is not None:
                return rc
        return self.procs[name].poll()

    def stop_all(self, timeout: float = 10.0) -> dict[str, Optional[int]]:
        """SIGINT to every running executable, then :meth:`stop` the ones still running."""
        running = [n for n in self.procs if self.alive(n)]
        for name in running:
            self.signal(name, signal.SIGINT)
        deadline = time.monotonic() + timeout
        rcs = {}
        for name in running:
            rcs[name] = self.wait(name, max(0.1, deadline - time.monotonic()))
        for name in running:
            if rcs[name] is None:
                rcs[name] = self.stop(name, 1.0)
        return rcs

    def log_text(self, name: str) -> str:
        try:
            return self.logs[name].read_text(errors='replace')
        except (KeyError, OSError):
            return ''

    def wait_log(self, name: str, pred: Callable[[str], bool], timeout: float) -> bool:
        return wait_until(lambda: pred(self.log_text(name)), timeout)
