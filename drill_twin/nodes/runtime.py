"""Running the drill_twin nodes: executors, bounded spinning, the ``main`` runner, shutdown.

The executables default to ``rclpy.experimental.EventsExecutor``: of the three executors
it costs the least CPU and has the lowest twin latency with the whole lab composed, and
the MultiThreadedExecutor misses timer ticks (figures: ``bench/README.md``,
``bench/bench_nodes.py``).
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from typing import Callable, Iterable, Sequence

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from drill_twin.errors import DrillTwinError

#: Fast DDS participant profile applied unless the user names one: a participant that
#: stops announcing (a killed process) leaves every peer's graph after 2 s instead of 20 s
FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8"?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="drill_twin" is_default_profile="true"><rtps><builtin>
    <discovery_config>
      <leaseDuration><sec>2</sec></leaseDuration>
      <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
    </discovery_config>
  </builtin></rtps></participant>
</profiles>
"""
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
EXECUTORS = ('events', 'single', 'multi')
DEFAULT_EXECUTOR = 'events'


def prepare_middleware(environ=os.environ) -> None:
    """Set up Fast DDS for nodes that crash and restart; call before ``rclpy.init``.

    With Fast DDS (the default RMW): removes the shared-memory segments of dead processes
    (``fastdds shm clean``, which keeps every segment a live process holds locked), and
    unless the user names a profile file (FASTRTPS_/FASTDDS_DEFAULT_PROFILES_FILE), points
    FASTRTPS_DEFAULT_PROFILES_FILE at :data:`FASTDDS_PROFILE` (2 s participant lease).
    Set ``DRILL_TWIN_DDS_SETUP=0`` to leave the middleware as configured.
    """
    if environ.get('DRILL_TWIN_DDS_SETUP', '1') == '0' or \
            environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') != 'rmw_fastrtps_cpp':
        return
    tool = Path(sys.executable).parent / 'fastdds'
    if tool.exists():
        try:
            subprocess.run([str(tool), 'shm', 'clean'], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, timeout=10, check=False)
        except (OSError, subprocess.TimeoutExpired):
            pass
    if not any(environ.get(v) for v in PROFILE_VARS):
        path = Path(tempfile.gettempdir()) / f'drill_twin_fastdds_{os.getuid()}.xml'
        try:
            if not path.exists() or path.read_text() != FASTDDS_PROFILE:
                tmp = path.with_suffix(f'.{os.getpid()}')
                tmp.write_text(FASTDDS_PROFILE)
                tmp.replace(path)
        except OSError:
            return
        environ[PROFILE_VARS[0]] = str(path)


def make_executor(kind: str, context=None):
    """'events' (rclpy.experimental.EventsExecutor), 'single' or 'multi'."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    if kind == 'multi':
        return MultiThreadedExecutor(context=context)
    raise ValueError(f'executor {kind!r} is invalid: expected events, single or multi')


def spin_until(executor, until: Callable[[], bool] | None = None,
               timeout: float | None = None, slice_s: float = 0.1) -> bool:
    """Spin ``executor`` in bounded slices until ``until()`` holds, or time runs out.

    Also stops when the executor's context shuts down. Bounded slices are what make
    SIGINT work with every executor: a Python signal handler only runs when control is
    back in the interpreter, and the EventsExecutor's ``spin()`` never returns there.
    Each slice ends by a future completed from a timer thread: the EventsExecutor does
    not honour its own timeout while callbacks are always ready (an overloaded lab).

    Parameters
    ----------
    executor : rclpy executor
    until : callable, optional
        Condition checked between slices; None spins until ``timeout`` or shutdown.
    timeout : float, optional
        Longest spin, s (None: no limit; 0: one pass over the ready work).
    slice_s : float
        Longest single ``spin_until_future_complete``, s.

    Returns
    -------
    bool
        ``until()`` at the end (False without ``until``).
    """
    done = until if until is not None else (lambda: False)
    deadline = None if timeout is None else time.monotonic() + timeout
    context = executor.context
    while not done() and context.ok():
        left = slice_s if deadline is None else min(slice_s, deadline - time.monotonic())
        wake = Future()
        timer = threading.Timer(max(left, 1e-3), wake.set_result, (None,))
        timer.daemon = True
        timer.start()
        try:
            executor.spin_until_future_complete(wake, timeout_sec=max(left, 0.0) + 1.0)
        finally:
            timer.cancel()
        if left <= 0:
            break
    return bool(done())


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
              prog: str = 'drill_twin', until: Callable[[], bool] | None = None) -> int:
    """The body of every node's ``main``: init, build nodes, spin, safe shutdown.

    Non-ROS option: ``--executor {events,single,multi}`` (default events). The spin also
    ends when ``until()`` holds (checked between slices).

    Shutdown, whatever ends the spin -- SIGINT, SIGTERM, an external context shutdown or
    an exception escaping a callback (every executor re-raises it from its spin) -- runs
    :func:`stop_nodes` (the drive's controlled stop: ramp to zero while publishing; a
    second SIGINT/SIGTERM cuts it short), then each node's ``close()`` while the context
    is still valid (the drive halts and publishes its final zero state), then destroys
    the nodes. Exit status: 0 after a signal or external shutdown; 2 for start-up errors
    (a parameter out of range, ...: one line on stderr); 1 after an exception in a
    callback (traceback on stderr: the software state is suspect, so the process does not
    carry on, it stops the drive and reports failure to whatever supervises it).
    """
    argv = list(sys.argv if args is None else args)
    ros_free = rclpy.utilities.remove_ros_args(argv)
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument('--executor', choices=EXECUTORS, default=DEFAULT_EXECUTOR,
                        help='rclpy executor (default: %(default)s)')
    opts = parser.parse_args(ros_free[1:])
    prepare_middleware()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    abort = threading.Event()

    def on_signal(*_) -> None:
        (abort if stop.is_set() else stop).set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    nodes: list[Node] = []
    executor = None
    rc = 0
    try:
        try:
            for factory in factories:
                nodes.append(factory())
            executor = make_executor(opts.executor)
            for node in nodes:
                executor.add_node(node)
        except (DrillTwinError, InvalidParameterValueException,
                InvalidParameterTypeException) as exc:
            print(f'{prog}: {exc}', file=sys.stderr)
            rc = 2
        else:
            spin_until(executor, lambda: stop.is_set() or bool(until and until()), slice_s=0.2)
    except ExternalShutdownException:
        pass
    except Exception:  # noqa: BLE001 - a failed callback: stop safely, report, exit 1
        print(f'{prog}: unexpected error in a callback, shutting down:', file=sys.stderr)
        traceback.print_exc()
        rc = 1
    finally:
        stop.set()
        stop_nodes(nodes, abort)
        close_nodes(nodes, executor)
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return rc


def take_pending(subscription):
    """One message the subscription holds that no executor handed over yet, else None.

    rclpy has no public take outside an executor; the recorder drains its queues at close
    so nothing it received is lost. This is the one place that calls the subscription's C
    handle (``handle.take_message``) directly.
    """
    try:
        with subscription.handle:
            return subscription.handle.take_message(subscription.msg_type, subscription.raw)
    except Exception:  # noqa: BLE001 - the context is already shut down
        return None


def stop_nodes(nodes: Iterable[Node], abort: threading.Event | None = None) -> None:
    """Run each node's ``controlled_stop(abort=...)`` (if any): the drive ramps to rest.

    Call before :func:`close_nodes` wherever nodes with actuators are shut down.
    """
    for node in nodes:
        stop = getattr(node, 'controlled_stop', None)
        if stop is not None:
            try:
                stop(abort=abort)
            except Exception as exc:  # noqa: BLE001 - shutdown must go on
                print(f'{node.get_name()}: error in the controlled stop: {exc}',
                      file=sys.stderr)


def close_nodes(nodes: Iterable[Node], executor=None) -> None:
    """Run each node's ``close()`` (final publications), then destroy the nodes."""
    for node in nodes:
        close = getattr(node, 'close', None)
        if close is not None:
            try:
                close()
            except Exception as exc:  # noqa: BLE001 - shutdown must go on
                print(f'{node.get_name()}: error while closing: {exc}', file=sys.stderr)
    if executor is not None:
        executor.shutdown()
    for node in nodes:
        node.destroy_node()
