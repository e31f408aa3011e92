"""Faults a) and b): the recorder killed, and stopped by a signal.

b) SIGTERM and SIGINT (run first, on a lab where nothing was killed yet): exit 0, a complete
indexed file, zero messages lost against the probe over the span both were subscribed.
a) SIGKILL: the file holds every message up to ``flush_interval`` before the kill; a
restarted recorder records every topic again within 8 s.
"""
from __future__ import annotations

import signal
import time
from typing import TYPE_CHECKING

from common import wait_until
from drill_twin.contract.units import NS_PER_S as NS
from fault.recordings import compare, read_recording, recording_info
from fault.report import fmt_s

if TYPE_CHECKING:
    from fault.session import FaultBench


def case_a(bench: FaultBench) -> None:
    """SIGKILL the recorder mid-run, then restart it to a new file."""
    print('\n(a) SIGKILL the recorder mid-run')
    path = bench.work / 'a_sigkill.mcap'
    bench.start_recorder(path)
    time.sleep(bench.rec_s)
    joined = bench.joined()
    t_kill = bench.lab.signal('recorder', signal.SIGKILL)
    rc = bench.lab.wait('recorder', 5.0)
    time.sleep(0.3)
    bench.killed_file = path
    recorded, warns = read_recording(path)
    topics = [t for t in bench.compare_topics if t in recorded or t in joined]
    c = compare(bench.probe, recorded, topics, t_kill, joined)
    last_log = max(max(v[0]) for v in recorded.values()) if recorded else None
    age = None if last_log is None else t_kill - last_log
    n_rec = sum(len(v[0]) for v in recorded.values())
    span_rate = sum(bench.probe.logs[t].count(t_kill - 2 * NS, t_kill) for t in topics) / 2
    oldest = None if c['oldest_lost_ns'] is None else t_kill - c['oldest_lost_ns']
    print(f'  recorder rc {rc}; file {path.stat().st_size} bytes, {n_rec} readable '
          f'messages, {len(warns)} RecordingWarning(s): {warns[0][:110] if warns else ""}')
    print(f'  script received {c["received"]} messages on {len(topics)} topics up to the '
          f'kill (in span), file has {c["matched"]} of them, lost {c["lost"]} '
          f'(= {c["lost"] / max(span_rate, 1e-9):.3f} s at {span_rate:.0f} msg/s); '
          f'oldest lost received {fmt_s(oldest)} before the kill')
    print_per_topic(c, only_lost=True)
    tol = 0.02
    bench.add('a', 'recorder SIGKILL: age of last recorded msg',
              f'<= {bench.flush_s:g} s (flush_interval)', f'{fmt_s(age)} before the kill',
              age is not None and age <= (bench.flush_s + tol) * NS and rc == -9)
    bench.add('a', 'recorder SIGKILL: msgs lost (received - rec.)',
              f'only the last {bench.flush_s:g} s',
              f'{c["received"]} - {c["matched"]} = {c["lost"]} lost, oldest '
              f'{fmt_s(oldest)} old', c['received'] > 0 and
              (oldest is None or oldest <= (bench.flush_s + tol) * NS))
    # restart to a new file: records again
    path2 = bench.work / 'a_restarted.mcap'
    t0 = time.time_ns()
    bench.start_recorder(path2)

    wanted = [t_ for t_ in bench.compare_topics if len(bench.probe.logs[t_].recv)]
    state: dict = {}

    def all_topics() -> bool:
        info, state['err'] = recording_info(path2)
        state['info'] = info
        topics = info['topics'] if info else {}
        state['missing'] = [t_ for t_ in wanted if not topics.get(t_, {}).get('count')]
        return not state['missing']
    ok = wait_until(all_topics, 8.0, poll=0.5)
    t1 = time.time_ns()
    info, missing = state.get('info'), state.get('missing', wanted)
    n = info['message_count'] if info else 0
    # a topic nobody received meanwhile had a silent publisher (an overloaded twin): that
    # is no fault of the recorder's, and is reported as such
    silent = [t_ for t_ in missing if not bench.probe.logs[t_].count(t0, t1)]
    unmatched = [t_ for t_ in missing if t_ not in silent]
    print(f'  restarted recorder: {n} messages on disk {(t1 - t0) / NS:.2f} s after its '
          f'start; topics without a message: {missing or "none"} ({len(silent)} silent for '
          "the script too); the script's /drive/command writer is matched with "
          f'{bench.cmd_matched} reader(s) (a SIGKILLed reader counts until its DDS lease '
          'expires)')
    bench.add('a', 'recorder restarted to a new file', 'records every live topic again (8 s)',
              f'{len(wanted) - len(missing)}/{len(wanted)} topics, {n} msgs on disk '
              f'{(t1 - t0) / NS:.1f} s after start'
              + (f'; silent for the script too: {", ".join(silent)}' if silent else ''),
              (ok or not unmatched) and n > 0,
              '' if not unmatched else f'nothing recorded on {", ".join(unmatched)}, which '
              'the script received meanwhile: the restarted recorder is not matched by '
              'those publishers')


def print_per_topic(c: dict, only_lost: bool = False) -> None:
    """Received / recorded / lost per topic of a :func:`~fault.recordings.compare`."""
    for topic, (n, m, lost) in c['topics'].items():
        if lost or not only_lost:
            at = c['where'].get(topic)
            extra = '' if at is None else (
                f'  (first lost {at[0]:.3f} s into the span; recorder receive gap '
                f'around it {"-" if at[1] is None else f"{at[1]:.3f} s"})')
            print(f'    {topic:<30} received {n:>6}  recorded {m:>6}  lost {lost:>4}{extra}')


def case_b(bench: FaultBench) -> None:
    """SIGTERM, then SIGINT to the recorder: file complete, nothing lost."""
    for sig, name, fname in ((signal.SIGTERM, 'SIGTERM', 'b_sigterm.mcap'),
                             (signal.SIGINT, 'SIGINT', 'b_sigint.mcap')):
        print(f'\n(b) {name} to the recorder')
        path = bench.work / fname
        if not (bench.lab.alive('recorder') and bench.recorder_file == path):
            if bench.lab.alive('recorder'):
                bench.lab.stop('recorder')
            bench.start_recorder(path)
        time.sleep(bench.rec_s)
        joined = bench.joined()
        t_sig = bench.lab.signal('recorder', sig)
        rc = bench.lab.wait('recorder', 15.0)
        stop_s = (time.time_ns() - t_sig) / NS
        info, err = recording_info(path)
        indexed = bool(info and info['indexed'])
        recorded, warns = read_recording(path)
        topics = [t for t in bench.compare_topics if t in recorded or t in joined]
        c = compare(bench.probe, recorded, topics, t_sig, joined)
        print(f'  recorder rc {rc} after {stop_s:.2f} s; indexed {indexed}, '
              f'{info["message_count"] if info else 0} messages, {len(warns)} warning(s) '
              f'{err}')
        ages = '' if not c['lost'] else (
            f' (received by the script {(t_sig - c["newest_lost_ns"]) / 1e6:.1f} to '
            f'{(t_sig - c["oldest_lost_ns"]) / 1e6:.1f} ms before the signal)')
        print(f'  over the common span: script received {c["received"]}, file has '
              f'{c["matched"]}, lost {c["lost"]}{ages}')
        print_per_topic(c, only_lost=True)
        if sig == signal.SIGTERM:
            bench.complete_file = path if indexed else bench.complete_file
        bench.add('b', f'recorder {name}: file complete, msgs lost',
                  'rc 0, indexed, 0 lost',
                  f'rc {rc}, indexed {"yes" if indexed else "NO"}, {c["lost"]} lost of '
                  f'{c["received"]}', rc == 0 and indexed and c['lost'] == 0
                  and c['received'] > 0 and not warns)
