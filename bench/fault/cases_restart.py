"""Fault r): SIGKILL and restart of each lab node, N times in a row, with the lab running.

A restart reconnects when, within the bound, the restarted node receives its peers' data
and its peers receive its data (each direction seen through a message that can only
exist if that link works), and, for the drive, when ``/drive/enable`` answers the first
call made once the service is ready.
"""
from __future__ import annotations

import signal
import statistics
import time
from typing import Callable, Optional
import re

from common import wait_until
from drill_twin.contract.units import NS_PER_S as NS
from fault.session import SPEED, FaultBench

BOUND_S = 5.0
#: the nodes restarted, in this order; 'sensors' is the accelerometer and strain gauge
RESTART_NODES = ('servo_drive', 'rig', 'twin', 'recorder', 'analysis', 'sensors')
EXECUTABLES = {'sensors': ('accelerometer', 'strain_gauge')}
LOG_STAMP_RE = re.compile(r'\[(\d+)\.(\d+)\]')


def first_after(bench: FaultBench, topic: str, t_ns: int) -> Optional[int]:
    """Receive time (ns) of the probe's first message on ``topic`` after ``t_ns``."""
    log = bench.probe.logs[topic]
    i = log.index_after(t_ns)
    return log.recv[i] if i < len(log.recv) else None


def fresh_perf(bench: FaultBench, prefix: str, t_ns: Optional[int]) -> Optional[int]:
    """Receive time of the first ``prefix`` performance report after ``t_ns`` with a fresh
    drive state at SPEED (the node receives the running drive)."""
    if t_ns is None:
        return None
    return next((recv for recv, v in list(bench.probe.perf[prefix])
                 if recv > t_ns and v.get('drive_stale') == 0.0
                 and abs(v.get('drive_speed_rad_s', 0.0) - SPEED) < 0.01), None)


def at_speed_after(bench: FaultBench, t_ns: int) -> Optional[int]:
    """Receive time of the first drive state after ``t_ns`` at SPEED (the drive follows
    the probe's commands)."""
    return next((recv for _, v, _, recv in list(bench.probe.drive)
                 if recv > t_ns and abs(v - SPEED) <= 0.01), None)


def first_enable(bench: FaultBench, timeout: float = 20.0) -> str:
    """Wait for /drive/enable, then ONE call: '' if it succeeded, else what happened."""
    client = bench.probe.enable_client
    t = time.monotonic()
    if not wait_until(client.service_is_ready, timeout):
        return 'service never ready'
    ready = time.monotonic() - t
    fut = client.call_async(bench.probe._SetBool.Request(data=True))
    if wait_until(fut.done, 3.0) and fut.result() is not None:
        r = fut.result()
        return '' if r.success else f'first enable call refused: {r.message}'
    fut.cancel()
    client.remove_pending_request(fut)
    return f'first enable call unanswered within 3 s (ready after {ready:.2f} s)'


def checks(bench: FaultBench, node: str, t0: int) -> dict[str, Callable[[], Optional[int]]]:
    """name -> time (ns) the link was seen, or None yet, for a restart of ``node`` at t0."""
    seen = lambda topic, after=None: (  # noqa: E731
        lambda: first_after(bench, topic, t0 if after is None else after()))
    if node == 'servo_drive':
        return {'in: drive follows the probe command': lambda: at_speed_after(bench, t0),
                'out: rig hears the drive': lambda: fresh_perf(
                    bench, 'rig', at_speed_after(bench, t0)),
                'out: twin hears the drive': lambda: fresh_perf(
                    bench, 'twin', at_speed_after(bench, t0))}
    if node == 'rig':
        return {'in: rig hears the drive': lambda: fresh_perf(bench, 'rig', t0),
                'out: probe hears /rig/truth': seen('/rig/truth'),
                'out: sensors hear /rig/samples': seen('/rig/accel', seen('/rig/samples'))}
    if node == 'twin':
        return {'in: twin hears the drive': lambda: fresh_perf(bench, 'twin', t0),
                'out: analysis hears /twin/accel': seen('/analysis/twin_accel_filtered',
                                                        seen('/twin/accel'))}
    if node == 'analysis':
        return {'in: analysis hears /rig/accel': seen('/analysis/accel_filtered'),
                'in: analysis hears /twin/accel': seen('/analysis/twin_accel_filtered'),
                'out: probe hears /diagnostics': seen('/diagnostics')}
    if node == 'sensors':
        return {'in+out: accelerometer': seen('/rig/accel'),
                'in+out: strain gauge': seen('/rig/torque'),
                'out: analysis hears /rig/accel': seen('/analysis/accel_filtered',
                                                       seen('/rig/accel'))}
    if node == 'recorder':
        def joined() -> Optional[int]:
            j = bench.joined()
            want = [t for t in bench.compare_topics if t != '/drive/command']
            return max(j[t] for t in want) if all(t in j for t in want) else None

        path = bench.recorder_file

        def writes() -> Optional[int]:
            try:
                return time.time_ns() if path.stat().st_size > 20000 else None
            except OSError:
                return None
        return {'in: recorder joined every topic': joined,
                'in: recorder writes received data': writes}
    raise ValueError(node)


def up_ns(bench: FaultBench, exe: str, timeout: float = 20.0) -> Optional[int]:
    """Stamp (ns) of the first log line of the current ``exe`` process: its node is built."""
    found: list[int] = []

    def first() -> bool:
        m = LOG_STAMP_RE.search(bench.lab.log_text(exe))
        if m:
            found.append(int(m.group(1)) * NS + int(m.group(2).ljust(9, '0')[:9]))
        return bool(found)
    return found[0] if wait_until(first, timeout) else None


def restart_once(bench: FaultBench, node: str, k: int
                 ) -> tuple[Optional[float], Optional[float], str]:
    """SIGKILL + restart ``node``; (start-up s, reconnect s after it or None, note)."""
    exes = EXECUTABLES.get(node, (node,))
    for exe in exes:
        bench.lab.signal(exe, signal.SIGKILL)
    for exe in exes:
        bench.lab.wait(exe, 5.0)
    if node == 'servo_drive' and bench.args.wait_dead_server:
        t = time.monotonic()
        wait_until(lambda: not bench.probe.enable_client.service_is_ready(), 30.0)
        print(f'  the killed drive server /drive/enable left the graph after '
              f'{time.monotonic() - t:.2f} s')
    if node == 'recorder':
        bench.recorder_file = bench.work / f'restart_{k}.mcap'
        t0 = bench.lab.start('recorder', f'output:={bench.recorder_file}', 'overwrite:=true')
    else:
        t0 = min(bench.lab.start(exe) for exe in exes)
    notes = []
    if node == 'servo_drive':
        first = first_enable(bench)
        if first:
            notes.append(first)
            bench.probe.enable(True, 20.0)
    up = max((u for u in (up_ns(bench, exe) for exe in exes) if u is not None), default=t0)
    links = checks(bench, node, t0)
    deadline = up + int(3 * BOUND_S * NS)
    wait_until(lambda: all(f() is not None for f in links.values()),
               max(0.1, (deadline - time.time_ns()) / NS))
    times = {name: f() for name, f in links.items()}
    missing = [name for name, t in times.items() if t is None]
    notes += [f'{name} {(t - up) / NS:.2f}' for name, t in times.items() if t is not None]
    if missing:
        return (up - t0) / NS, None, '; '.join(notes + [f'MISSING {m}' for m in missing])
    return (up - t0) / NS, max(0.0, (max(times.values()) - up) / NS), '; '.join(notes)


def case_r(bench: FaultBench) -> None:
    """``--restarts N`` SIGKILL + restarts of each node; one row per node."""
    n = bench.args.restarts
    nodes = [x for x in bench.args.restart_nodes.split(',') if x]
    print(f'\n(r) SIGKILL + restart, {n} times per node: {", ".join(nodes)}')
    if not bench.lab.alive('recorder'):
        bench.start_recorder(bench.work / 'restart_0.mcap')
    k = 0
    for node in nodes:
        times, starts, fails, first_fail = [], [], 0, 0
        for i in range(n):
            k += 1
            start, dt, note = restart_once(bench, node, k)
            starts.append(start)
            first_fail += 'first enable' in note or 'never ready' in note
            ok = dt is not None and dt <= BOUND_S
            fails += not ok
            print(f'  {node} #{i + 1}: start-up {start:.2f} s, '
                  + (f'reconnected {dt:.2f} s after' if ok else
                     f'NOT reconnected within {BOUND_S:g} s after') + f' ({note})')
            if dt is not None:
                times.append(dt)
            time.sleep(0.5)
        ok_n = n - fails
        med = f'{statistics.median(times):.2f}' if times else '-'
        mx = f'{max(times):.2f}' if times else '-'
        extra = f'; first enable call failed {first_fail}/{n}' if node == 'servo_drive' \
            else ''
        bench.add('r', f'{node} SIGKILL + restart x{n}',
                  f'{n}/{n} reconnect both ways <= {BOUND_S:g} s',
                  f'{ok_n}/{n}; median {med} s, max {mx} s after start-up (median '
                  f'{statistics.median(starts):.2f} s){extra}',
                  fails == 0 and first_fail == 0)
