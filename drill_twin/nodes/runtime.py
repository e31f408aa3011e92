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

from drill_twin.errors import ConfigError, DrillTwinError

#: SO_RCVBUF asked for each UDP socket (bytes; Linux grants at most net.core.rmem_max, and
#: Fast DDS keeps what it was granted). A participant that (re)starts into a running lab is
#: sent every peer's endpoint announcements at once: with the 208 KiB default a restarted
#: node's discovery socket dropped 227 datagrams in one burst (/proc/net/udp), recovered
#: only by Fast DDS's re-sends; with 4 MiB the lab's UDP receive drops over 10 restarts
#: fell from 553 (6 restarts) to 0 (2026-12-25, bench/README.md "fault_injection.py").
RECEIVE_BUFFER = 4 * 1024 * 1024
#: Fast DDS profiles applied unless the user names one (:func:`profile_kind` picks). Each:
#: a participant that stops announcing (a killed process) leaves every peer's graph after
#: 2 s instead of 20 s. ``loopback`` and ``udp``: UDPv4 alone, no shared memory -- Fast DDS
#: 2.14's shared-memory transport deadlocks writers and deafens restarted readers after
#: SIGKILLs (README "Fault injection"; eProsima/Fast-DDS#6484). ``loopback`` is discovery
#: range LOCALHOST done in the profile: UDPv4 bound to 127.0.0.1, discovery by unicast to
#: the 32 first participant ports of 127.0.0.1, no multicast; rmw_fastrtps (Jazzy) adds
#: shared memory to a LOCALHOST participant whatever the profile says, so
#: :func:`prepare_middleware` runs it as SYSTEM_DEFAULT, which leaves the profile alone.
#: ``lease``: the transports as rmw and Fast DDS set them.
_HEAD = """<?xml version="1.0" encoding="UTF-8"?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
"""
_UDP = """  <transport_descriptors>
    <transport_descriptor>
      <transport_id>drill_twin_udp</transport_id>
      <type>UDPv4</type>
      <receiveBufferSize>{rcvbuf}</receiveBufferSize>{extra}
    </transport_descriptor>
  </transport_descriptors>
"""
_LOOPBACK = """
      <maxInitialPeersRange>32</maxInitialPeersRange>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>"""
_PARTICIPANT = """  <participant profile_name="drill_twin" is_default_profile="true">
  <rtps>{transports}
    <builtin>
      <discovery_config>
        <leaseDuration><sec>2</sec></leaseDuration>
        <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
      </discovery_config>{locators}
    </builtin>
  </rtps>
  </participant>
</profiles>
"""
_USE_UDP = """
    <userTransports><transport_id>drill_twin_udp</transport_id></userTransports>
    <useBuiltinTransports>false</useBuiltinTransports>"""
_LOCAL_DISCOVERY = """
      <metatrafficUnicastLocatorList><locator><udpv4/></locator></metatrafficUnicastLocatorList>
      <initialPeersList><locator><udpv4><address>127.0.0.1</address></udpv4></locator>
      </initialPeersList>"""
PROFILES = {
    'loopback': _HEAD + _UDP.format(rcvbuf=RECEIVE_BUFFER, extra=_LOOPBACK)
    + _PARTICIPANT.format(transports=_USE_UDP, locators=_LOCAL_DISCOVERY),
    'udp': _HEAD + _UDP.format(rcvbuf=RECEIVE_BUFFER, extra='')
    + _PARTICIPANT.format(transports=_USE_UDP, locators=''),
    'lease': _HEAD + _PARTICIPANT.format(transports='', locators=''),
}
#: the profile of the lab's discovery range (LOCALHOST)
FASTDDS_PROFILE = PROFILES['loopback']
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
EXECUTORS = ('events', 'single', 'multi')
DEFAULT_EXECUTOR = 'events'
#: environment variable: seconds the main thread may stay inside one call while spinning
#: before the process exits with status 1 (0: never)
HANG_ENV = 'DRILL_TWIN_HANG_TIMEOUT'
DEFAULT_HANG_TIMEOUT = 10.0


def prepare_middleware(environ=os.environ) -> None:
    """Set up Fast DDS for nodes that crash and restart; call before ``rclpy.init``.

    With Fast DDS (the default RMW): removes the shared-memory segments of dead processes
    (``fastdds shm clean``, which keeps every segment a live process holds locked), and
    unless the user names a profile file (FASTRTPS_/FASTDDS_DEFAULT_PROFILES_FILE), points
    FASTRTPS_DEFAULT_PROFILES_FILE at the profile :func:`profile_kind` picks (2 s
    participant lease; UDPv4 instead of shared memory). For ``loopback`` under discovery
    range LOCALHOST it sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` (and drops
    ``ROS_LOCALHOST_ONLY``): the profile keeps discovery and traffic on 127.0.0.1 itself.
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
    if any(environ.get(v) for v in PROFILE_VARS):
        return
    kind = profile_kind(environ)
    path = profile_path(environ)
    try:
        if not path.exists() or path.read_text() != PROFILES[kind]:
            tmp = path.with_suffix(f'.{os.getpid()}')
            tmp.write_text(PROFILES[kind])
            tmp.replace(path)
    except OSError:
        return
    environ[PROFILE_VARS[0]] = str(path)
    if kind == 'loopback' and discovery_range(environ) == 'LOCALHOST':
        environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
        environ.pop('ROS_LOCALHOST_ONLY', None)


def discovery_range(environ=os.environ) -> str:
    """rmw's discovery range: ``ROS_AUTOMATIC_DISCOVERY_RANGE``, else LOCALHOST when the
    deprecated ``ROS_LOCALHOST_ONLY=1``, else SUBNET (upper case)."""
    scope = environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '').strip().upper()
    if scope:
        return scope
    return 'LOCALHOST' if environ.get('ROS_LOCALHOST_ONLY') == '1' else 'SUBNET'


def profile_kind(environ=os.environ) -> str:
    """Which of :data:`PROFILES` suits the environment: 'loopback', 'udp' or 'lease'.

    'lease' when ``FASTDDS_BUILTIN_TRANSPORTS`` is set (the user chose the transports) or
    LOCALHOST comes with ``ROS_STATIC_PEERS`` (peers that may be other hosts, which the
    loopback profile cannot reach: rmw's LOCALHOST, shared memory included, stays);
    'loopback' for LOCALHOST and OFF; 'udp' for SUBNET and SYSTEM_DEFAULT.

    >>> profile_kind({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'})
    'loopback'
    >>> profile_kind({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'})
    'udp'
    >>> profile_kind({'ROS_LOCALHOST_ONLY': '1', 'ROS_STATIC_PEERS': 'rig-pc'})
    'lease'
    """
    scope = discovery_range(environ)
    if environ.get('FASTDDS_BUILTIN_TRANSPORTS') or \
            scope == 'LOCALHOST' and environ.get('ROS_STATIC_PEERS', '').strip():
        return 'lease'
    return 'loopback' if scope in ('LOCALHOST', 'OFF') else 'udp'


def profile_path(environ=os.environ) -> Path:
    """Where :func:`prepare_middleware` writes the profile (one file per user and kind)."""
    return Path(tempfile.gettempdir()) / \
        f'drill_twin_fastdds_{os.getuid()}_{profile_kind(environ)}.xml'


def hang_timeout(environ=os.environ) -> float:
    """``DRILL_TWIN_HANG_TIMEOUT`` in s (default 10; 0: no watchdog), checked."""
    text = environ.get(HANG_ENV, '')
    if not text:
        return DEFAULT_HANG_TIMEOUT
    try:
        value = float(text)
    except ValueError:
        value = float('nan')
    if not 0.0 <= value <= 3600.0:
        raise ConfigError(f'{HANG_ENV}={text!r} is invalid: allowed [0, 3600] s (0: off)')
    return value


def watch_for_hang(prog: str, timeout: float, done: threading.Event,
                   beats: list[int]) -> None:
    """Exit the process (status 1) when the main thread stays in one call for ``timeout`` s.

    A live writer of Fast DDS 2.14 can block for ever in its shared-memory transport
    (``SharedMemManager::Port::regenerate_port`` waiting on an interprocess mutex) after a
    reader's process was SIGKILLed (eProsima/Fast-DDS#6484); the node then publishes
    nothing, answers no signal and vanishes from new peers' graphs. Exiting lets the
    supervisor restart it. Progress is a spin slice ending (``beats[0]`` counts them) or
    the main thread using CPU time: a hung thread shows neither for ``timeout`` s (it
    sleeps on a lock); a saturated one, whose slices may not end for many seconds at load
    30, keeps using CPU. A stopped process (SIGSTOP) restarts the count. Runs in a daemon
    thread until ``done`` is set.
    """
    if timeout <= 0.0:
        return
    main_id = threading.main_thread().ident
    try:
        cpu_clock = time.pthread_getcpuclockid(main_id)
    except (AttributeError, OSError):   # not on Linux: slices only
        cpu_clock = None

    def watch() -> None:
        period = min(1.0, timeout / 4)
        last, since = None, time.monotonic()
        checked = since
        while not done.wait(period):
            frame = sys._current_frames().get(main_id)
            where = (beats[0], None if cpu_clock is None else
                     time.clock_gettime_ns(cpu_clock))
            now = time.monotonic()
            paused = now - checked > 3 * period    # the process was stopped (SIGSTOP)
            checked = now
            if where != last or paused:
                last, since = where, now
            elif now - since >= timeout and frame is not None:
                code = frame.f_code
                print(f'{prog}: the main thread has been inside one call for {timeout:g} s '
                      f'without using CPU ({code.co_name}, {code.co_filename}:'
                      f'{frame.f_lineno}): hung (a Fast '
                      'DDS shared-memory deadlock after a peer was killed?); exiting with '
                      f'status 1 for the supervisor to restart it ({HANG_ENV}=0: never)',
                      file=sys.stderr, flush=True)
                os._exit(1)
            del frame
    threading.Thread(target=watch, name='hang-watchdog', daemon=True).start()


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
    carry on, it stops the drive and reports failure to whatever supervises it), and at
    once (``os._exit``) when the main thread hangs in one call while spinning
    (:func:`watch_for_hang`).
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
    watched = threading.Event()
    try:
        try:
            hang_s = hang_timeout()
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
            beats = [0]

            def ended() -> bool:        # between slices: progress for the hang watchdog
                beats[0] += 1
                return stop.is_set() or bool(until and until())
            watch_for_hang(prog, hang_s, watched, beats)
            spin_until(executor, ended, slice_s=0.2)
    except ExternalShutdownException:
        pass
    except Exception:  # noqa: BLE001 - a failed callback: stop safely, report, exit 1
        print(f'{prog}: unexpected error in a callback, shutting down:', file=sys.stderr)
        traceback.print_exc()
        rc = 1
    finally:
        stop.set()
        watched.set()      # the spin is over: a long close (a recorder's index) is no hang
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
