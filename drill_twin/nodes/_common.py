"""Shared plumbing of the drill_twin nodes: QoS, time stamps, executors, ``main`` runner.

QoS: every publisher *offers* RELIABLE / VOLATILE / KEEP_LAST. A reliable offer is
compatible with both kinds of subscriber -- the recorder asks for reliable and records
what was offered, a plotting tool may ask for best effort -- while a best-effort offer
would lock lossless consumers out. KEEP_LAST (never KEEP_ALL) keeps a slow subscriber
from blocking the real-time publishers. Depths are about half a second of data, so a
subscriber can stall that long without losing samples. Measured with
``bench/bench_nodes.py`` (2 CPUs, the whole lab composed, 7150 msg/s, a subscriber in
another process): 100 % delivered with a reliable and with a best-effort subscriber;
the reliable one costs the lab 0.26 instead of 0.19 CPU-s per s.

Executor: the executables default to ``rclpy.experimental.EventsExecutor``. The same
bench, same load: EventsExecutor 0.21-0.26 CPU-s/s, worst twin latency 7-12 ms;
SingleThreadedExecutor 0.49-0.55 CPU-s/s, 10-20 ms; MultiThreadedExecutor 0.6-1.0
CPU-s/s, misses timer ticks and falls behind (400-900 ms, backlog skips).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import traceback
from typing import Callable, Iterable, Sequence

import numpy as np
import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from drill_twin.errors import DrillTwinError

NS_PER_S = 1_000_000_000


def reliable(depth: int) -> QoSProfile:
    """RELIABLE, VOLATILE, KEEP_LAST ``depth``."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(max(1, depth)),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def stream_qos(rate_hz: float) -> QoSProfile:
    """Per-sample sensor streams (/rig/truth, /rig/accel, /twin/...): ~2 s of samples.

    2 s, not 0.5 s: bench/fault_injection.py saw a recorder on a loaded machine lose
    10-80 consecutive samples when DDS resends came after a 0.5 s history had moved on.
    """
    return reliable(min(10000, max(10, int(rate_hz * 2.0))))


#: /drive/state, /rig/samples, diagnostics: low-rate, ~0.5 s or more of messages
STATE_QOS = reliable(50)
#: /drive/command: a command stream; only the latest matters but none may be lost
COMMAND_QOS = reliable(1000)  # a burst of commands is queued, checked and counted, not lost


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time -> integer ns."""
    return stamp.sec * NS_PER_S + stamp.nanosec


def set_stamp(stamp, t_ns: int) -> None:
    """Write integer ns into a builtin_interfaces/Time in place."""
    sec, nsec = divmod(int(t_ns), NS_PER_S)
    stamp.sec = sec
    stamp.nanosec = nsec


def split_stamps(t_ns: np.ndarray) -> tuple[list[int], list[int]]:
    """int64 ns array -> (sec list, nanosec list) of Python ints (rosidl wants int)."""
    t = np.asarray(t_ns, dtype=np.int64)
    return (t // NS_PER_S).tolist(), (t % NS_PER_S).tolist()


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


EXECUTORS = ('events', 'single', 'multi')
DEFAULT_EXECUTOR = 'events'


def spin_until_stopped(executor, stop: threading.Event, context=None,
                       slice_s: float = 0.2) -> None:
    """Spin in bounded slices until ``stop`` is set or the context shuts down.

    Bounded slices are what make SIGINT work with every executor: a Python signal
    handler only runs when control is back in the interpreter's main loop, and the
    EventsExecutor's ``spin()`` never returns there (measured: it ignores SIGINT).
    """
    never = Future()
    ok = (lambda: context.ok()) if context is not None else rclpy.ok
    while not stop.is_set() and ok():
        executor.spin_until_future_complete(never, timeout_sec=slice_s)


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
              prog: str = 'drill_twin') -> int:
    """The body of every node's ``main``: init, build nodes, spin, safe shutdown.

    Non-ROS option: ``--executor {events,single,multi}`` (default events).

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
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    abort = threading.Event()

    def on_signal(*_) -> None:
        (abort if stop.is_set() else stop).set()

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, on_signal)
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
            spin_until_stopped(executor, stop)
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


__all__ = ['COMMAND_QOS', 'STATE_QOS', 'stream_qos', 'reliable', 'stamp_ns', 'set_stamp',
           'split_stamps', 'make_executor', 'run_nodes', 'spin_until_stopped', 'stop_nodes',
           'close_nodes']
