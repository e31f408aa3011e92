"""What the bench scripts share: import path, arguments, timing, ROS isolation, children.

Importing this module makes ``drill_twin`` importable from this checkout when the package
is not installed. Figures and how to run each script: ``bench/README.md``.
"""
from __future__ import annotations

import argparse
import atexit
import importlib.util
import os
from pathlib import Path
import signal
import statistics
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Optional

REPO = Path(__file__).resolve().parents[1]

if importlib.util.find_spec('drill_twin') is None:     # run from a plain checkout
    sys.path.insert(0, str(REPO))


# -- arguments and timing --------------------------------------------------------------------
def arg_parser(doc: Optional[str]) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` described by the first line of a script's docstring."""
    return argparse.ArgumentParser(description=(doc or '').strip().splitlines()[0])


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """``(fn(), wall time in s)``."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def load_average(n: int = 3) -> str:
    """The first ``n`` load averages (1, 5, 15 min), as the scripts print them."""
    return ' '.join(f'{x:.2f}' for x in os.getloadavg()[:n])


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time of ``repeats`` calls of ``fn``, s."""
    return statistics.median(timed(fn)[1] for _ in range(repeats))


# -- ROS ---------------------------------------------------------------------------------------
def isolate_ros(first_domain: int, span: int) -> str:
    """Keep this run's DDS traffic on this host, on a per-process domain.

    ``ROS_DOMAIN_ID`` defaults to ``first_domain + pid % span`` (a value already in the
    environment wins); ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set to ``LOCALHOST``.
    Returns the domain id.
    """
    os.environ.setdefault('ROS_DOMAIN_ID', str(first_domain + os.getpid() % span))
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return os.environ['ROS_DOMAIN_ID']


def wait_until(pred: Callable[[], bool], timeout: float, poll: float = 0.05) -> bool:
    """Poll ``pred`` every ``poll`` s until it is true or ``timeout`` s passed; ``pred()``."""
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)


# -- child processes (own process group each, always ended) ----------------------------------
_CHILDREN: set = set()
_CHILDREN_LOCK = threading.Lock()


def killpg(proc: subprocess.Popen, sig: int) -> None:
    """Send ``sig`` to the process group of ``proc`` (gone already: nothing)."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def kill_children() -> None:
    """SIGKILL every child process group still running (atexit, emergencies)."""
    with _CHILDREN_LOCK:
        procs = list(_CHILDREN)
    for proc in procs:
        if proc.poll() is None:
            killpg(proc, signal.SIGKILL)
    for proc in procs:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass


atexit.register(kill_children)


def popen(args: list[str], **kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen`` in a new session, stdin closed, ended at exit at the latest."""
    proc = subprocess.Popen(args, start_new_session=True, stdin=subprocess.DEVNULL, **kwargs)
    with _CHILDREN_LOCK:
        _CHILDREN.add(proc)
    return proc


def forget(proc: subprocess.Popen) -> None:
    """Stop tracking a child that has exited."""
    with _CHILDREN_LOCK:
        _CHILDREN.discard(proc)


class CmdResult:
    """Outcome of :func:`run_cmd`: exit status (None on timeout), output, wall time in s."""

    def __init__(self, args, rc, out, err, wall, timed_out):
        self.args, self.rc, self.out, self.err = args, rc, out, err
        self.wall, self.timed_out = wall, timed_out

    @property
    def traceback(self) -> bool:
        """Whether a Python traceback was printed."""
        return 'Traceback (most recent call last)' in (self.out + self.err)


def run_cmd(args: list[str], timeout: float, env: Optional[dict] = None) -> CmdResult:
    """Run a command in its own process group; SIGKILL the group after ``timeout`` s."""
    t0 = time.monotonic()
    proc = popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                 errors='replace', env=env)
    timed_out = False
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        killpg(proc, signal.SIGKILL)
        try:
            out, err = proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            out, err = '', ''
    finally:
        if proc.poll() is None:
            killpg(proc, signal.SIGKILL)
        forget(proc)
    return CmdResult(args, None if timed_out else proc.returncode, out or '', err or '',
                     time.monotonic() - t0, timed_out)
