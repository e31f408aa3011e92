"""Faults d) and e): the servo drive stopped or killed, and a flood of commands.

d) SIGTERM: after a controlled stop the last ``/drive/state`` has zero speed for the probe,
the rig and the twin; SIGKILL: the rig and twin hold the last speed after
``drive_timeout``; after each, a restarted drive is followed again.
e) 10 000 mixed commands as fast as possible, then 1000 paced at 500/s: speed and
acceleration limits hold, invalid commands that reach the drive are refused and counted,
the next valid command is followed within the ramp time.
"""
from __future__ import annotations

import itertools
import math
import random
import re
import signal
import time
from typing import TYPE_CHECKING, Optional

from common import wait_until
from drill_twin.contract.units import NS_PER_S as NS
from fault.session import SPEED

if TYPE_CHECKING:
    from fault.session import FaultBench

TARGET2 = 5.236         # rad/s (50 rpm), the command after the flood
FLOOD_N = 10_000
#: commands/s the drive takes off its queue at least (bound of the backlog's drain time)
DRAIN_RATE = 1000.0
REFUSED_RE = re.compile(r'\((\d+) refused so far\)')


def case_d(bench: FaultBench) -> None:
    """SIGTERM the drive, restart it; SIGKILL it, restart it."""
    drive_sigterm(bench)
    check_restart(bench, 'SIGTERM')
    drive_sigkill(bench)
    check_restart(bench, 'SIGKILL')


def check_restart(bench: FaultBench, after: str) -> None:
    """Restart the drive; the rig and the twin must follow it again."""
    t_en, t_at, perf = bench.restart_drive()
    print(f'  drive restarted: enabled {t_en:.2f} s, at speed {t_at:.2f} s after start; '
          f'{bench.perf_text(perf)}')
    bench.add('d', f'drive restarted after {after}', 'rig/twin follow it again',
              bench.perf_text(perf), bench.follows(perf, SPEED))


def drive_sigterm(bench: FaultBench) -> None:
    """SIGTERM: a controlled stop, the final zero state reaches every subscriber."""
    print('\n(d) SIGTERM the servo drive')
    probe = bench.probe
    v_before = probe.drive_speed()
    t_sig = bench.lab.signal('servo_drive', signal.SIGTERM)
    rc = bench.lab.wait('servo_drive', 15.0)
    t_exit = time.time_ns()
    exit_s = (t_exit - t_sig) / NS
    time.sleep(0.3)
    after = [d for d in probe.drive if d[3] >= t_sig]
    last = probe.drive[-1] if probe.drive else None
    # a controlled stop (ramp at max_acceleration) may precede the final zero state
    ramp_acc = max((abs(b[1] - a[1]) / ((b[0] - a[0]) / NS)
                    for a, b in zip(after, after[1:-1]) if b[0] > a[0]), default=0.0)
    # ramp, plus up to 0.5 s waiting for the final zero state to be acknowledged,
    # plus 2 s for the process to shut down (the stop bound: stop time + 2 s;
    # 1 s was a speed figure: 3.06 s for a 1.05 s ramp at load 15)
    stop_bound = abs(v_before or 0.0) / bench.max_acc + 2.5
    perf = bench.wait_perf(t_exit + int((bench.drive_timeout + 1.0) * NS))
    held = bench.perf_text(perf)
    tail = ', '.join(f'{d[1]:.6g}' for d in after[-3:])
    print(f'  drive rc {rc} {exit_s:.2f} s after the signal (bound {stop_bound:.2f} s); '
          f'speed before {v_before}; {len(after)} state(s) after the signal (ramp '
          f'{ramp_acc:.3f} rad/s^2), last speeds {tail}; then {held}')
    final_zero = (bool(after) and last is not None and last[1] == 0.0 and rc == 0
                  and exit_s <= stop_bound and ramp_acc <= bench.max_acc * (1 + 1e-6))
    models_zero = all(v is not None and v.get('drive_stale') == 1.0
                      and v.get('drive_speed_rad_s') == 0.0 for v in perf.values())
    bench.add('d', 'drive SIGTERM: last /drive/state', 'speed 0 (script, rig, twin)',
              f'rc {rc} after {exit_s:.2f} s, {v_before:.3f} -> {last[1]:g} rad/s '
              f'({len(after)} states, ramp {ramp_acc:.2f} rad/s^2); {held}',
              final_zero and models_zero,
              '' if final_zero and models_zero else
              'the final zero state did not reach every subscriber: it is published '
              'right before the node is destroyed (servo_drive.close)')


def drive_sigkill(bench: FaultBench) -> None:
    """SIGKILL: the rig and the twin hold the last speed and report the drive stale."""
    print('\n(d) SIGKILL the servo drive')
    probe = bench.probe
    time.sleep(0.5)
    v_last = probe.drive_speed()
    t_kill = bench.lab.signal('servo_drive', signal.SIGKILL)
    rc = bench.lab.wait('servo_drive', 5.0)
    t_check = t_kill + int((bench.drive_timeout + 1.0) * NS)
    perf = bench.wait_perf(t_check)
    truth_hz = probe.logs['/rig/truth'].count(t_check, time.time_ns()) / (
        (time.time_ns() - t_check) / NS)
    ok = rc == -9 and truth_hz > 500
    parts = []
    for p, v in perf.items():
        if v is None:
            ok = False
            parts.append(f'{p}: no report')
            continue
        stale, speed = v.get('drive_stale'), v.get('drive_speed_rad_s')
        ok &= stale == 1.0 and abs(speed - v_last) <= 1e-4 * max(1.0, abs(v_last))
        parts.append(f'{p}: stale {stale:g}, holds {speed:g}')
    print(f'  drive rc {rc}; last speed {v_last}; {"; ".join(parts)}; rig/truth '
          f'{truth_hz:.0f} Hz')
    bench.add('d', 'drive SIGKILL: rig/twin hold last speed',
              f'stale=1, speed = last ({v_last:.4g})', '; '.join(parts), ok)


def refused_counts(bench: FaultBench) -> list[int]:
    """Every running refusal count the drive has logged so far."""
    return [int(m) for m in REFUSED_RE.findall(bench.lab.log_text('servo_drive'))]


#: markers are out-of-range commands no flood sends: 123457, 123458, ... rad/s
MARKER_BASE = 123456.0
_MARKERS = itertools.count(1)


def refusal_marker(bench: FaultBench) -> tuple[Optional[int], int]:
    """The drive's running refusal count once every command sent before is counted:
    (count, markers sent), count None if no marker's own log line showed.

    The drive logs refusals at most once a second, each line with the running count. So:
    wait until no refusal line came for 1.2 s (a flood's backlog may still be draining),
    send a marker of a unique value, and read the count from that marker's own line (the
    value is in it); if the throttle swallowed it (a backlog refusal was logged just
    before), send another. Every marker sent is itself a refusal in the count.
    """
    sent = 0
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        while time.monotonic() < deadline:           # quiet for 1.2 s
            n0 = len(refused_counts(bench))
            time.sleep(1.2)
            if len(refused_counts(bench)) == n0:
                break
        value = MARKER_BASE + next(_MARKERS)
        line = re.compile(rf'drive command {value:g} rad/s refused.*\((\d+) refused so far\)')
        bench.probe.publish(value)
        sent += 1
        if wait_until(lambda: line.search(bench.lab.log_text('servo_drive')) is not None,
                      3.0):
            return int(line.search(bench.lab.log_text('servo_drive')).group(1)), sent
    return None, sent


def flood_values(bench: FaultBench, n: int, seed: int) -> tuple[list[float], int]:
    """valid, NaN, +max, out of range, -max in turn; returns (values, invalid count)."""
    rng = random.Random(seed)
    vmax = bench.max_speed
    bad = (vmax * 1.001, -vmax * 1.5, math.inf, -math.inf, 1e9, -1e300)
    values, invalid = [], 0
    for i in range(n):
        v = (rng.uniform(-vmax, vmax), math.nan, vmax, bad[(i // 5) % len(bad)],
             -vmax)[i % 5]
        invalid += not (math.isfinite(v) and abs(v) <= vmax)
        values.append(v)
    return values, invalid


def case_e(bench: FaultBench) -> None:
    """Flood /drive/command, then pace the same mix; limits, refusals, follow-up."""
    print(f'\n(e) flood /drive/command with {FLOOD_N} commands')
    probe = bench.probe
    if not bench.lab.alive('servo_drive'):
        bench.restart_drive()
    elif abs((probe.drive_speed() or 0.0) - SPEED) > 0.01:
        ok, msg = probe.enable(True)
        probe.speed = SPEED
        if not ok or probe.wait_speed(SPEED, 0.01, SPEED / bench.max_acc + 5.0) is None:
            raise RuntimeError(f'drive not running before the flood: {msg}')
    vmax = bench.max_speed
    r0, _ = refusal_marker(bench)
    values, invalid = flood_values(bench, FLOOD_N, 11)
    cmd_log = probe.logs['/drive/command']
    probe.speed = None
    time.sleep(0.15)
    n_cmd0 = len(cmd_log.recv)
    t0 = time.time_ns()
    for v in values:
        probe.publish(v)
    t1 = time.time_ns()
    probe.speed = TARGET2        # the next valid command, then 10 Hz
    v_end = probe.drive_speed()
    ramp = abs(v_end - TARGET2) / bench.max_acc + 5 * bench.tau + 0.5
    t_follow = probe.wait_speed(TARGET2, 0.01, ramp + 5.0, after_ns=t1)
    follow = None if t_follow is None else (t_follow - t1) / NS
    # The drive's reliable queue (COMMAND_QOS) still holds flood commands at t1, valid ones
    # among them, and follows them in order before the next one: the bound is the speed
    # path it actually travelled after t1 at max_acceleration (a drive that stalls or
    # ramps slower than its limit still fails), not just the straight ramp from v_end.
    # While that backlog drains the drive may hold a speed: DRAIN_RATE bounds its pace.
    path = travelled(probe.drive, v_end, t1, t_follow)
    ramp = max(ramp, path / bench.max_acc + 5 * bench.tau + 0.5
               + command_depth() / DRAIN_RATE)
    r1, sent1 = refusal_marker(bench)
    heard = len(cmd_log.recv) - n_cmd0
    rejected = None if r0 is None or r1 is None else r1 - r0 - sent1
    # the same mix paced at 500/s: what the drive counts when every command arrives
    paced, paced_invalid = flood_values(bench, 1000, 12)
    probe.speed = None
    t2 = time.monotonic()
    for i, v in enumerate(paced):
        delay = t2 + i / 500.0 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        probe.publish(v)
    probe.speed = TARGET2
    r2, sent2 = refusal_marker(bench)
    paced_rejected = None if r1 is None or r2 is None else r2 - r1 - sent2
    t_end = time.time_ns()
    states = [d for d in probe.drive if t0 - NS <= d[3] <= t_end]
    vs = [abs(v) for _, v, _, _ in states]
    acc = [abs(b[1] - a[1]) / ((b[0] - a[0]) / NS)
           for a, b in zip(states, states[1:]) if b[0] > a[0]]
    v_peak = max(vs) if vs else math.nan
    a_peak = max(acc) if acc else math.nan
    rate = FLOOD_N / max(1e-9, (t1 - t0) / NS)
    print(f'  flood: {FLOOD_N} commands ({invalid} invalid) in {(t1 - t0) / NS:.3f} s '
          f"({rate:.0f}/s); the script's own /drive/command subscriber (depth 5000) got "
          f'{heard} (incl. markers)')
    print(f'  drive refusal count (log): {r0} before, {r1} after ({sent1} marker(s)) -> '
          f'{rejected} refused in the flood')
    print(f'  paced: 1000 commands ({paced_invalid} invalid) at 500/s -> '
          f'{paced_rejected} refused (count {r2}, {sent2} marker(s))')
    print(f'  /drive/state over {len(states)} states: peak |speed| {v_peak:.4f} rad/s '
          f'(max {vmax:g}), peak |accel| {a_peak:.4f} rad/s^2 (max {bench.max_acc:g})')
    print(f'  after the flood ({v_end:.3f} rad/s) {TARGET2} rad/s commanded: reached in '
          f'{"-" if follow is None else f"{follow:.3f}"} s (ramp bound {ramp:.2f} s)')
    bench.add('e', 'flood: speed / acceleration limits',
              f'|w| <= {vmax:g}, |dw/dt| <= {bench.max_acc:g}',
              f'{v_peak:.4f} rad/s, {a_peak:.4f} rad/s^2 ({len(states)} states)',
              len(states) > 100 and v_peak <= vmax * (1 + 1e-9)
              and a_peak <= bench.max_acc * (1 + 1e-6))
    # Documented bound: every invalid command that reaches the drive is refused and
    # counted (paced run: all of them reach it). A flood faster than the drive's
    # executor overflows its KEEP_LAST queue (COMMAND_QOS depth): those commands are
    # dropped by DDS before the drive sees them -- never acted upon, so the limits
    # above still hold -- and are reported here, not counted as refusals.
    note = '' if rejected == invalid else (
        f'{invalid - (rejected or 0)} invalid flood commands were dropped by DDS before '
        f'the drive (queue depth {command_depth()}, {rate:.0f} cmd/s); never acted upon')
    bench.add('e', 'flood: invalid commands refused and counted',
              'paced: all counted; flood: refused <= invalid, none acted upon',
              f'{rejected} of {invalid} reached and refused ({rate:.0f} cmd/s); '
              f'paced 500/s: {paced_rejected} of {paced_invalid}',
              paced_rejected == paced_invalid and (rejected or 0) <= invalid, note)
    bench.add('e', 'flood: next valid command followed',
              f'<= {ramp:.2f} s (path / max acc + 5 tau + 0.5 + drain)',
              '-' if follow is None else f'{follow:.2f} s to {TARGET2} rad/s',
              follow is not None and follow <= ramp)


def travelled(drive: list, v_start: float, t0_ns: int, t1_ns: Optional[int]) -> float:
    """Total variation of /drive/state's speed from ``v_start`` over the states in
    ``[t0_ns, t1_ns]`` (receive stamps), rad/s."""
    if t1_ns is None:
        return 0.0
    speeds = [v_start] + [d[1] for d in drive if t0_ns <= d[3] <= t1_ns]
    return sum(abs(b - a) for a, b in zip(speeds, speeds[1:]))


def command_depth() -> int:
    """Depth of the drive's /drive/command subscription queue."""
    from drill_twin.nodes.qos import COMMAND_QOS
    return COMMAND_QOS.depth
