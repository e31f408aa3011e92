"""Fault c): kill -9 and restart the twin, then the rig.

Bounds: the drive state goes on (>= 80 % of its rate), the other model node keeps
publishing, the restarted node's first message reaches the probe within
``RESTART_BOUND_S`` of its node being up (its first log line: the start-up before it,
imports and kernels loading, is printed, not bounded; it took 3-16 s on 2 loaded cores),
and the analysis reports the gap with a length between
the down time and the gap the probe saw.
"""
from __future__ import annotations

import signal
import time
from typing import TYPE_CHECKING

from common import wait_until
from drill_twin.contract.units import NS_PER_S as NS
from fault.cases_restart import up_ns

if TYPE_CHECKING:
    from fault.session import FaultBench

RESTART_BOUND_S = 5.0  # node up (first log line) -> first message of a restarted node
#: how much later than the script the analysis may match a restarted writer, s (a reliable
#: endpoint announcement lost and re-sent at Fast DDS's 1 s endpoint-discovery heartbeat)
MATCH_SKEW_S = 1.0


def case_c(bench: FaultBench) -> None:
    """kill -9 the twin, restart it; then the same for the rig."""
    for name, topic, other, stream in (('twin', '/twin/state', '/rig/truth', 'twin_state'),
                                       ('rig', '/rig/truth', '/twin/state', 'truth')):
        kill_restart(bench, name, topic, other, stream)


def kill_restart(bench: FaultBench, name: str, topic: str, other: str, stream: str) -> None:
    """kill -9 the model node ``name``, restart it; the others run on, the gap is reported.

    ``topic`` is what it publishes, ``other`` the other model node's topic, ``stream`` the
    prefix of the analysis node's counters for ``topic``.
    """
    print(f'\n(c) kill -9 the {name}, restart it')
    probe = bench.probe
    log = probe.logs[topic]
    before = [d for d in probe.diags if d[0] < time.time_ns()]
    diag0 = before[-1][3] if before else {}
    t_kill = bench.lab.signal(name, signal.SIGKILL)
    rc = bench.lab.wait(name, 5.0)
    time.sleep(bench.outage_s)
    t_start = bench.lab.start(name)
    got = wait_until(lambda: log.index_after(t_start) < len(log.recv), 30.0)
    i_old = max(0, log.index_after(t_kill) - 1)
    if not got:
        bench.add('c', f'{name} kill -9 / restart', f'resumes <= {RESTART_BOUND_S:g} s',
                  f'no {topic} within 30 s of the restart', False,
                  bench.lab.log_text(name)[-300:])
        return
    i_new = log.index_after(t_start)
    t_first = log.recv[i_new]
    t_up = up_ns(bench, name, 5.0) or t_start
    resume = (t_first - t_up) / NS
    span = max(1, t_first - t_kill)
    drive_hz = probe.logs['/drive/state'].count(t_kill, t_first) / (span / NS)
    other_hz = probe.logs[other].count(t_kill, t_first) / (span / NS)
    effort = [e for t, _v, e, recv in probe.drive if t_kill + NS < recv < t_first]
    # the analysis reports on its next period(s) after the first new sample
    wait_until(lambda: any(d[0] > t_first + int(1.2 * NS) for d in probe.diags), 6.0)
    after = [d for d in probe.diags if d[0] > t_first + int(1.2 * NS)]
    diag1 = after[0][3] if after else {}
    msgs = [d[2] for d in probe.diags if t_kill < d[0] <= (after[0][0] if after
                                                           else t_kill)]
    gaps = diag1.get(f'{stream}_gaps', 0) - diag0.get(f'{stream}_gaps', 0)
    missing = diag1.get(f'{stream}_missing', 0) - diag0.get(f'{stream}_missing', 0)
    rate = diag1.get(f'{stream}_nominal_rate_hz') or 1000.0
    rep_gap = (missing + gaps) / rate
    # every stamp gap the script saw up to that report (a restarted node may skip
    # backlog while it warms up): the analysis counts all of them
    t_diag = after[0][0] if after else time.time_ns()
    j_end = max(i_new, log.index_after(t_diag - int(0.1 * NS)))
    st = log.stamp[i_old:j_end]
    jumps = [b - a for a, b in zip(st, st[1:]) if b - a > 1.5 * NS / rate]
    seen_gap = sum(jumps) / NS
    said = any(f'{topic}: ' in m and 'gap(s)' in m for m in msgs)
    print(f'  {name} rc {rc}; restarted after {bench.outage_s:g} s outage; start-up '
          f'{(t_up - t_start) / NS:.2f} s, first {topic} {resume:.2f} s after it')
    print(f'  during the outage: /drive/state {drive_hz:.1f} Hz, {other} '
          f'{other_hz:.0f} Hz' + (f', drive effort {effort[-1]:g} N*m' if effort
                                  else ''))
    print(f'  {topic} stamps: the script saw {len(jumps)} gap(s) totalling '
          f'{seen_gap:.3f} s up to the next analysis report (largest '
          f'{max(jumps, default=0) / NS:.3f} s); the node was down '
          f'{(t_start - log.stamp[i_new - 1]) / NS:.3f} s (last sample -> restart)')
    print(f'  analysis /diagnostics: '
          f'{stream}_gaps +{gaps:g}, {stream}_missing +{missing:g} '
          f'(= {rep_gap:.3f} s at {rate:g} Hz); messages: '
          f'{"; ".join(sorted(set(m[:90] for m in msgs)))[:300]}')
    ok_rest = rc == -9 and drive_hz >= 0.8 * bench.drive_rate and other_hz > 100
    ok_resume = resume <= RESTART_BOUND_S
    # the true gap lies between the down time (last old sample -> process start)
    # and what the script saw, give or take the skew between two subscribers matching the
    # new writer: either may match it first (the script later: a longer gap seen; the
    # analysis later: a longer gap reported, 70 ms in a CI run of 2026-12-25)
    down = (t_start - log.stamp[i_new - 1]) / NS
    ok_gap = gaps >= 1 and down - 0.02 <= rep_gap <= seen_gap + MATCH_SKEW_S
    bench.add('c', f'{name} kill -9: others keep running',
              f'drive state >= {0.8 * bench.drive_rate:g} Hz',
              f'drive {drive_hz:.0f} Hz, {other} {other_hz:.0f} Hz', ok_rest)
    bench.add('c', f'{name} restart: resumes publishing',
              f'<= {RESTART_BOUND_S:g} s after start-up', f'{resume:.2f} s (start-up '
              f'{(t_up - t_start) / NS:.2f} s)', ok_resume)
    bench.add('c', f'{name} gap in analysis diagnostics',
              'reported, down <= length <= seen + 1 s',
              f'reported {gaps:g} gap(s), {rep_gap:.3f} s; down {down:.3f} s, seen '
              f'{seen_gap:.3f} s ({len(jumps)} gap(s))', ok_gap and said)
    time.sleep(1.0)
