"""Fault r): SIGKILL and restart of each lab node, N times in a row, with the lab running.

A restart reconnects when, within the bound, the restarted node receives its peers' data
and its peers receive its data (each direction seen through a message that can only
exist if that link works). For the drive, restarts alternate between the two ways a
supervisor can restart it: at once (the killed ``/drive/enable`` server is still in the
client's graph for up to a DDS lease, ~2 s: the client does what the README says, each
call bounded to 1 s and retried, and must be answered within the bound), and once the
killed server has left the graph (systemd ``RestartSec=3``): then the first call made once
``wait_for_service`` returns must be answered.
"""
from __future__ import annotations

from bisect import bisect_left
import math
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
    """Publish time (source timestamp, ns) of the probe's first message on ``topic``
    published after ``t_ns``.

    Publish times, not the probe's receive times: under load the probe handles messages
    late, and a message a killed process sent before its death would count as new.
    """
    log = bench.probe.logs[topic]
    src = log.src
    for i in range(log.index_after(t_ns), len(src)):   # src <= recv: none before
        if src[i] > t_ns:
            return src[i]
    return None


def perf_stamp(v: dict) -> int:
    """When a performance report was made (its header stamp, ns)."""
    return int(v.get('_stamp_ns', 0))


def fresh_perf(bench: FaultBench, prefix: str, t_ns: Optional[int]) -> Optional[int]:
    """Time of the first ``prefix`` performance report made after ``t_ns`` with a fresh
    drive state at SPEED (a restarted rig or twin receives the running drive: before its
    first drive state it reports 0 rad/s, or stale)."""
    if t_ns is None:
        return None
    return next((perf_stamp(v) for _, v in list(bench.probe.perf[prefix])
                 if perf_stamp(v) > t_ns and v.get('drive_stale') == 0.0
                 and abs(v.get('drive_speed_rad_s', 0.0) - SPEED) < 0.01), None)


def stale_then_fresh(bench: FaultBench, prefix: str, t_kill: int,
                     t_new: Optional[int]) -> Optional[int]:
    """Time of the first ``prefix`` report made after ``t_new`` (the restarted drive's
    first state) with a fresh drive state, once a report made after ``t_kill`` said stale:
    the node noticed the drive's death and hears the new drive (its model may lag behind
    the ramp under load, so its speed is not compared)."""
    if t_new is None:
        return None
    perf = [v for _, v in list(bench.probe.perf[prefix])]
    stale_at = next((perf_stamp(v) for v in perf if perf_stamp(v) > t_kill
                     and v.get('drive_stale') == 1.0), None)
    if stale_at is None:
        return None
    return next((perf_stamp(v) for v in perf if perf_stamp(v) > max(t_new, stale_at)
                 and v.get('drive_stale') == 0.0), None)


def states_after(bench: FaultBench, t_ns: int) -> list[tuple[int, float, float, int]]:
    """The drive states the probe received after ``t_ns`` (one stamped later was)."""
    drive = bench.probe.drive
    return drive[bisect_left(drive, t_ns, key=lambda d: d[3]):]


def at_speed_after(bench: FaultBench, t_ns: int) -> Optional[int]:
    """Stamp of the first drive state stamped after ``t_ns`` at SPEED (the drive follows
    the probe's commands)."""
    return next((t for t, v, _, _ in states_after(bench, t_ns)
                 if t > t_ns and abs(v - SPEED) <= 0.01), None)


def first_state_after(bench: FaultBench, t_ns: int) -> Optional[int]:
    """Stamp of the first drive state stamped after ``t_ns``."""
    return next((t for t, _, _, _ in states_after(bench, t_ns) if t > t_ns), None)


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


def retried_enable(bench: FaultBench, timeout: float = 30.0) -> tuple[Optional[int], str]:
    """The README's client: each /drive/enable call bounded to 1 s, retried; (answer ns)."""
    ok, msg = bench.probe.enable(True, timeout)
    return (time.time_ns(), '') if ok else (None, f'enable with retries failed: {msg}')


def checks(bench: FaultBench, node: str, t0: int, t_kill: int
           ) -> dict[str, Callable[[], Optional[int]]]:
    """name -> time (ns) the link was seen, or None yet, for a restart of ``node`` at t0."""
    def seen(topic: str, after: Optional[Callable[[], Optional[int]]] = None):
        def check() -> Optional[int]:
            t = t0 if after is None else after()
            return None if t is None else first_after(bench, topic, t)
        return check
    if node == 'servo_drive':
        return {'in: drive follows the probe command': lambda: at_speed_after(bench, t0),
                'out: probe hears /drive/state': lambda: first_state_after(bench, t0),
                'out: rig hears the drive': lambda: stale_then_fresh(
                    bench, 'rig', t_kill, first_state_after(bench, t0)),
                'out: twin hears the drive': lambda: stale_then_fresh(
                    bench, 'twin', t_kill, first_state_after(bench, t0))}
    if node == 'rig':
        return {'in: rig hears the drive': lambda: fresh_perf(bench, 'rig', t0),
                'out: probe hears /rig/truth': seen('/rig/truth'),
                'out: sensors hear /rig/samples': seen('/rig/accel', seen('/rig/samples'))}
    if node == 'twin':
        return {'in: twin hears the drive': lambda: fresh_perf(bench, 'twin', t0),
                'out: analysis hears /twin/accel': seen('/analysis/twin_accel_filtered',
                                                        seen('/twin/accel'))}
    if node == 'analysis':
        # each direction on its own: "in" from the new process's own counters, "out" from
        # its filtered streams and reports reaching the probe
        return {'in: analysis counts /rig/accel': lambda: counted_after(bench, 'rig_accel', t0),
                'in: analysis counts /twin/accel': lambda: counted_after(
                    bench, 'twin_accel', t0),
                'out: probe hears /analysis/accel_filtered': seen('/analysis/accel_filtered'),
                'out: probe hears /analysis/twin_accel_filtered': seen(
                    '/analysis/twin_accel_filtered'),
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


def first_seen(check: Callable[[], Optional[int]]) -> Callable[[], Optional[int]]:
    """``check`` remembering its first answer (a check stamped with the polling time, like
    the recorder's file growing, would otherwise report the time of its last poll)."""
    seen: list[int] = []

    def memo() -> Optional[int]:
        if not seen:
            t = check()
            if t is not None:
                seen.append(t)
        return seen[0] if seen else None
    return memo


def analysis_counts(bench: FaultBench, stream: str, after_ns: int = 0) -> dict[str, float]:
    """The live analysis's counters of ``stream`` in its last /diagnostics after ``after_ns``."""
    last = next((v for recv, _, _, v in reversed(list(bench.probe.diags))
                 if recv > after_ns), {})
    return {k: last.get(f'{stream}_{k}', math.nan)
            for k in ('accepted', 'out_of_order', 'duplicate', 'gaps')}


def counted_after(bench: FaultBench, stream: str, t_ns: int) -> Optional[int]:
    """When (ns) a restarted analysis started hearing ``stream``: from its first
    /diagnostics received after ``t_ns`` that counts accepted samples, the receive time less
    ``accepted / nominal rate`` (a new process's counters start at 0). Its input link, read
    apart from the link that brings its reports to the probe."""
    for recv, _, _, v in list(bench.probe.diags):
        n, rate = v.get(f'{stream}_accepted', 0.0), v.get(f'{stream}_nominal_rate_hz', 0.0)
        if recv > t_ns and n > 0 and rate > 0:
            return max(t_ns, recv - int(n / rate * NS))
    return None


def counts_note(before: dict[str, float], after: dict[str, float], stream: str) -> str:
    """What the analysis did with ``stream``'s samples over a restart (the counters' rise)."""
    return f'analysis {stream}: ' + ', '.join(
        f'{k} +{after[k] - before[k]:g}' for k in before)


def up_ns(bench: FaultBench, exe: str, timeout: float = 60.0) -> Optional[int]:
    """Stamp (ns) of the first log line of the current ``exe`` process: its node is built."""
    found: list[int] = []

    def first() -> bool:
        m = LOG_STAMP_RE.search(bench.lab.log_text(exe))
        if m:
            found.append(int(m.group(1)) * NS + int(m.group(2).ljust(9, '0')[:9]))
        return bool(found)
    return found[0] if wait_until(first, timeout) else None


def restart_once(bench: FaultBench, node: str, k: int, wait_dead: bool = False
                 ) -> tuple[Optional[float], Optional[float], str, str]:
    """SIGKILL + restart ``node``; (start-up s, reconnect s after it or None, note, first).

    ``first`` (the drive only): '' when the first enable call was answered (restarts with
    ``wait_dead``: the killed server has left the graph first) or the retrying client was
    answered within the bound (immediate restarts), else what failed.
    """
    exes = EXECUTABLES.get(node, (node,))
    watched = {'twin': 'twin_accel', 'sensors': 'rig_accel', 'rig': 'rig_accel'}.get(node)
    before = analysis_counts(bench, watched) if watched else {}
    t_kill = time.time_ns()
    for exe in exes:
        bench.lab.signal(exe, signal.SIGKILL)
    for exe in exes:
        bench.lab.wait(exe, 5.0)
    notes, first = [], ''
    if node == 'servo_drive' and wait_dead:
        t = time.monotonic()
        gone = wait_until(lambda: not bench.probe.enable_client.service_is_ready(), 30.0)
        notes.append(f'killed server left the graph after {time.monotonic() - t:.2f} s'
                     if gone else 'killed server still in the graph after 30 s')
    if bench.args.restart_delay > 0:
        time.sleep(bench.args.restart_delay)
    if node == 'recorder':
        bench.recorder_file = bench.work / f'restart_{k}.mcap'
        t0 = bench.lab.start('recorder', f'output:={bench.recorder_file}', 'overwrite:=true')
    else:
        t0 = min(bench.lab.start(exe) for exe in exes)
    answered = None
    if node == 'servo_drive':
        if wait_dead:
            first = first_enable(bench)
            if first:
                bench.probe.enable(True, 20.0)
            else:
                answered = time.time_ns()
        else:
            answered, first = retried_enable(bench)
    up = max((u for u in (up_ns(bench, exe) for exe in exes) if u is not None), default=t0)
    if answered is not None:
        notes.append(f'enable answered {(answered - up) / NS:.2f}'
                     + (' (first call)' if wait_dead else ' (retrying client)'))
        if not wait_dead and answered - up > BOUND_S * NS:
            first = f'retrying client answered {(answered - up) / NS:.2f} s after start-up'
    links = {name: first_seen(f) for name, f in checks(bench, node, t0, t_kill).items()}
    deadline = up + int(3 * BOUND_S * NS)
    wait_until(lambda: all(f() is not None for f in links.values()),
               max(0.1, (deadline - time.time_ns()) / NS))
    times = {name: f() for name, f in links.items()}
    missing = [name for name, t in times.items() if t is None]
    notes += [f'{name} {(t - up) / NS:.2f}' for name, t in times.items() if t is not None]
    if first:
        notes.append(first)
    if watched and node != 'analysis':
        notes.append(counts_note(before, analysis_counts(bench, watched), watched))
    if missing:
        return ((up - t0) / NS, None, '; '.join(notes + [f'MISSING {m}' for m in missing]),
                first)
    return (up - t0) / NS, max(0.0, (max(times.values()) - up) / NS), '; '.join(notes), first


def case_r(bench: FaultBench) -> None:
    """``--restarts N`` SIGKILL + restarts of each node; one row per node."""
    n = bench.args.restarts
    nodes = [x for x in bench.args.restart_nodes.split(',') if x]
    print(f'\n(r) SIGKILL + restart, {n} times per node: {", ".join(nodes)}')
    if not bench.lab.alive('recorder'):
        bench.start_recorder(bench.work / 'restart_0.mcap')
    # the links are checked at SPEED: case e ends at another speed
    bench.probe.speed = SPEED
    if bench.probe.wait_speed(SPEED, 0.01, SPEED / bench.max_acc + 10.0) is None:
        print(f'  warning: the drive is not at {SPEED} rad/s (at {bench.probe.drive_speed()})')
    k = 0
    for node in nodes:
        times, starts, fails = [], [], 0
        first_fail = {True: 0, False: 0}
        for i in range(n):
            k += 1
            # the drive: every second restart waits for the killed server to leave the
            # graph (a supervisor's RestartSec); --wait-dead-server: every restart does
            wait_dead = bench.args.wait_dead_server or i % 2 == 1
            start, dt, note, first = restart_once(bench, node, k, wait_dead)
            starts.append(start)
            first_fail[wait_dead] += bool(first)
            ok = dt is not None and dt <= BOUND_S and not first
            fails += not ok
            print(f'  {node} #{i + 1}: start-up {start:.2f} s, '
                  + (f'reconnected {dt:.2f} s after' if dt is not None and dt <= BOUND_S
                     else f'NOT reconnected within {BOUND_S:g} s after') + f' ({note})')
            if dt is not None:
                times.append(dt)
            time.sleep(0.5)
        ok_n = n - fails
        med = f'{statistics.median(times):.2f}' if times else '-'
        mx = f'{max(times):.2f}' if times else '-'
        extra = ''
        if node == 'servo_drive':
            n_wait = sum(bench.args.wait_dead_server or i % 2 == 1 for i in range(n))
            extra = (f'; first enable call after the dead server left answered '
                     f'{n_wait - first_fail[True]}/{n_wait}, retrying client answered '
                     f'<= {BOUND_S:g} s {n - n_wait - first_fail[False]}/{n - n_wait}')
        bench.add('r', f'{node} SIGKILL + restart x{n}',
                  f'{n}/{n} reconnect both ways <= {BOUND_S:g} s',
                  f'{ok_n}/{n}; median {med} s, max {mx} s after start-up (median '
                  f'{statistics.median(starts):.2f} s){extra}',
                  fails == 0)
