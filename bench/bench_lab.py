"""``drill-twin lab`` at the default rates: delivery, recording, real time, CPU (one run).

Runs the lab as a child process while a separate subscriber counts every per-sample topic;
per topic, over the stamps both saw: expected (1 ms grid), recorded, received, lost;
the twin's and rig's real-time factor and worst latency; the lab's CPU per wall second.
With ``--foxglove-client`` the lab also runs its Foxglove bridge and a WebSocket client
(test/foxglove_client.py) subscribes to every channel: the recorder must still lose nothing.
Run: ``python bench/bench_lab.py [--duration 60] [--foxglove-client]``. Figures:
``bench/README.md``.

``--sweep``: issue 14 item 4's set, the lab in both process modes (``--modes
single,multi``) side by side, interleaved, at each DAQ rate (``--rates
1000,2000,5000,10000``), two runs per cell: *run* -- ``lab --duration D --set
sensors.rate=R --record FILE`` with ``--capacity-check`` (auto): accepted (ran to the
end) or refused (exit 3) and how long after the start and after every node was up;
*stop* (``--stop-at S``, default 5; 0: no stop run) -- the same with ``--capacity-check
off`` and SIGTERM S s after the operator started the profile: the time from the SIGTERM to
the exit (target ``stop_timeout`` + 2 s). Per run: exit status, the recording indexed or
not, recorded and lost (the recorder's loss record) per per-sample topic,
``/drive/state`` rate (median and worst of the 1 s windows while the profile ran), rig and
twin real-time factor, CPU s per process, the load average; then one table of every run.
``--sigterm-at S`` also SIGTERMs the *run* runs.
``--replay-ceiling``: per mode, ``lab --replay SIM --rate R`` of a 30 s 100 rpm
``simulate`` recording at rising R (``--replay-rates``) until a run loses /rig/accel
samples: the highest R with 0 lost.
"""
from __future__ import annotations

import os
import re
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import arg_parser, forget, isolate_ros, killpg, load_average, popen, run_cmd
from drill_twin.contract import TOPICS
from drill_twin.contract.stamps import stamp_to_ns

#: the per-sample streams: every contract topic but the drive's
PER_SAMPLE = {t: name for t, name in TOPICS.items() if not t.startswith('/drive/')}


def _stamp(msg) -> int:
    return stamp_to_ns(msg.header.stamp)


#: what the Foxglove client of --foxglove-client received, per topic
FOXGLOVE_RECEIVED: dict[str, int] = {}


def foxglove_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def attach_client(port: int, timeout: float, stop: threading.Event) -> None:
    """Connect to the lab's bridge once it listens; subscribe to every channel as it appears."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'test'))
    from foxglove_client import FoxgloveClient
    end = time.monotonic() + timeout
    client = None
    while client is None and not stop.is_set() and time.monotonic() < end:
        try:
            client = FoxgloveClient(port)
        except OSError:
            time.sleep(0.2)
    if client is None:
        return
    subscribed: set[str] = set()
    while not stop.is_set():
        for topic in set(client.channels) - subscribed:
            client.subscribe(topic)
            subscribed.add(topic)
        time.sleep(0.2)
    FOXGLOVE_RECEIVED.update({t: client.count(t) for t in subscribed})
    client.close()


def run_lab(extra: list[str], rec: Path, sigterm_at: float, timeout: float) -> dict:
    """One ``drill-twin lab`` run (own process group): exit, timing, output, figures.

    ``sigterm_at`` > 0: SIGTERM that many s after the operator logged that the profile
    started (the drive turning), whatever the start-up took.
    """
    cmd = [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--record', str(rec),
           '--overwrite', '--no-report', *extra]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    proc = popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                 errors='replace')
    chunks: dict[str, list[str]] = {'out': [], 'err': []}
    started = threading.Event()

    def read(stream, key):
        for line in stream:
            chunks[key].append(line)
            if 'profile started' in line:
                started.set()

    readers = [threading.Thread(target=read, args=(proc.stdout, 'out'), daemon=True),
               threading.Thread(target=read, args=(proc.stderr, 'err'), daemon=True)]
    for th in readers:
        th.start()
    sig_t = None
    deadline = t0 + timeout
    try:
        if sigterm_at > 0:
            while not started.is_set() and proc.poll() is None and time.monotonic() < deadline:
                started.wait(0.1)
            if proc.poll() is None and started.is_set():
                time.sleep(sigterm_at)
                if proc.poll() is None:
                    sig_t = time.monotonic()
                    proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        killpg(proc, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        forget(proc)
    for th in readers:
        th.join(5)
    out, err = ''.join(chunks['out']), ''.join(chunks['err'])
    end = time.monotonic()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = {'rc': proc.returncode, 'wall_s': end - t0,
         'exit_after_sigterm_s': None if sig_t is None else end - sig_t,
         'cpu_total_s': (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
         'out': out, 'err': err}
    m = re.search(r'OVERLOAD: .*?stopped ([0-9.]+) s after start \(([0-9.]+) s after', err)
    r['refused_at_s'] = f'{m.group(1)} ({m.group(2)} after up)' if m else None
    m = re.search(r'child processes stopped in: (.*)', out)
    r['stop_s'] = m.group(1) if m else None
    m = re.search(r'CPU time: (.*?) \(total', out)
    r['cpu_s'] = {k: float(v) for k, v in re.findall(r'(\w+) ([0-9.]+) s', m.group(1))} \
        if m else {}
    for prefix in ('rig', 'twin'):
        m = re.search(rf'  {prefix}: real_time_factor_median ([0-9.e+-]+)', out)
        r[f'{prefix}_rtf'] = float(m.group(1)) if m else float('nan')
    return r


def drive_windows(rec: Path) -> tuple[float, float, int]:
    """``/drive/state`` rate while the profile ran (from the operator's first to its last
    ``/drive/command``, by publish time; the whole run if there is none): median and
    worst count over whole 1 s windows of the states' stamps, and the number of windows."""
    from drill_twin.recording.reader import iter_messages
    cmds = [pub for _, _, _, pub, _ in iter_messages(rec, ['/drive/command'])]
    stamps = np.array(sorted(_stamp(m) for *_, m in iter_messages(rec, ['/drive/state'])))
    if stamps.size < 2:
        return float('nan'), float('nan'), 0
    lo, hi = (min(cmds), max(cmds)) if len(cmds) > 1 else (stamps[0], stamps[-1])
    edges = np.arange(lo, hi - 10**9 + 1, 10**9)
    if not edges.size:
        return float('nan'), float('nan'), 0
    counts = np.searchsorted(stamps, edges + 10**9) - np.searchsorted(stamps, edges)
    return float(np.median(counts)), float(counts.min()), int(edges.size)


def recording_figures(rec: Path) -> dict:
    """Indexed, per-sample topics recorded / lost (loss record), /drive/state rate."""
    from drill_twin.recording.summary import summary
    try:
        info = summary(rec)
    except Exception as exc:  # noqa: BLE001 - reported in the table
        return {'indexed': False, 'error': str(exc)}
    loss = info.get('loss') or {}
    topics = {t: (info['topics'].get(t, {}).get('count', 0), loss.get(t, {}).get('lost', 0))
              for t in PER_SAMPLE}
    median, worst, windows = drive_windows(rec)
    return {'indexed': info['indexed'], 'topics': topics, 'drive_hz': median,
            'drive_hz_worst_1s': worst, 'drive_windows': windows,
            'lost': {t: int(v.get('lost', 0)) for t, v in loss.items() if v.get('lost')},
            'lost_total': sum(v.get('lost', 0) for v in loss.values())}


def _cell(r: dict) -> str:
    """One markdown row of the --sweep table."""
    lost = ', '.join(f'{t} {n}' for t, n in sorted(r.get('lost', {}).items())) or '0'
    if r['kind'] == 'run':
        verdict = (f'refused at {r["refused_at_s"]} s' if r['refused_at_s']
                   else 'accepted' if r['rc'] == 0 else f'rc {r["rc"]}')
        stop = '-'
    else:
        verdict = f'rc {r["rc"]}'
        stop = ('no SIGTERM' if r['exit_after_sigterm_s'] is None
                else f'{r["exit_after_sigterm_s"]:.1f} s')
    cpu = ' / '.join(f'{v:.1f}' for v in r['cpu_s'].values())
    return (f'| {r["rate"] / 1000:g} kHz | {r["mode"]} | {r["kind"]} | {r["load"]} | {verdict} '
            f'| {stop} | {r.get("indexed")} | {r.get("drive_hz", float("nan")):.0f} '
            f'({r.get("drive_hz_worst_1s", float("nan")):.0f}, {r.get("drive_windows", 0)} w) '
            f'| {lost} | {r["rig_rtf"]:.2f} / {r["twin_rtf"]:.2f} | {cpu} |')


def sweep(args) -> int:
    """``--sweep``: both process modes side by side at each DAQ rate (module docstring)."""
    tmp = Path(tempfile.mkdtemp(prefix='bench_lab_sweep_'))
    print(f'load average at start: {load_average()}')
    rows = []
    kinds = [('run', args.capacity_check, args.sigterm_at)]
    if args.stop_at > 0:
        kinds.append(('stop', 'off', args.stop_at))
    for rate in args.rates:
        for kind, check, sigterm in kinds:
            for mode in args.modes:
                rec = tmp / f'{mode}_{rate:g}_{kind}.mcap'
                extra = ['--processes', mode, '--duration', str(args.duration), '--speed-rpm',
                         '100', '--set', f'sensors.rate={rate:g}', '--capacity-check', check]
                load = load_average(1)
                r = run_lab(extra, rec, sigterm, args.duration + 120)
                r.update(recording_figures(rec), mode=mode, rate=rate, load=load, kind=kind)
                rows.append(r)
                accel = r.get('topics', {}).get('/rig/accel', (0, 0))
                print(f'{rate:>6g} Hz {mode:<6} {kind:<4} load {load:>5}: rc {r["rc"]}, '
                      f'refused at {r["refused_at_s"]} s, exit '
                      f'{r["exit_after_sigterm_s"] or 0:.2f} s after SIGTERM (children: '
                      f'{r["stop_s"]}), indexed {r.get("indexed")}, /rig/accel {accel[0]} '
                      f'recorded {accel[1]} lost, lost {r.get("lost") or 0}, drive '
                      f'{r.get("drive_hz", float("nan")):.0f} Hz median (worst 1 s '
                      f'{r.get("drive_hz_worst_1s", float("nan")):.0f}), RTF rig '
                      f'{r["rig_rtf"]:.3f} twin {r["twin_rtf"]:.3f}, CPU '
                      + ', '.join(f'{k} {v:.1f}' for k, v in r['cpu_s'].items())
                      + f' (total {r["cpu_total_s"]:.1f} s in {r["wall_s"]:.1f} s wall)',
                      flush=True)
                if r['rc'] not in (0, 3):
                    print(r['err'][-1500:])
    print(f'load average at end: {load_average()}')
    print('\n| rate | mode | run | load | accepted / refused (s after start (after up)) '
          '| SIGTERM to exit | indexed | drive Hz median (worst, 1 s windows) | lost '
          '| RTF rig / twin | CPU s per process |')
    print('|---|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        print(_cell(r))
    return 0


def replay_ceiling(args) -> int:
    """``--replay-ceiling``: the highest replay rate with 0 lost, per mode."""
    from drill_twin.recording.summary import summary
    tmp = Path(tempfile.mkdtemp(prefix='bench_lab_replay_'))
    sim = tmp / 'sim30.mcap'
    made = run_cmd([sys.executable, '-m', 'drill_twin.cli.main', 'simulate', '--duration',
                    '30', '--speed-rpm', '100', '--out', str(sim), '--no-progress'], 600)
    if made.rc != 0:
        print(made.err[-2000:])
        return 1
    source = summary(sim)['topics']['/rig/accel']['count']
    print(f'load average at start: {load_average()}; '
          f'source: {source} /rig/accel samples')
    best = {}
    for mode in args.modes:
        best[mode] = None
        for rate in args.replay_rates:
            rec = tmp / f'{mode}_{rate:g}.mcap'
            load = load_average(1)
            r = run_lab(['--processes', mode, '--replay', str(sim), '--rate', f'{rate:g}'],
                        rec, 0.0, 30.0 / rate + 180)
            f = recording_figures(rec)
            got = f.get('topics', {}).get('/rig/accel', (0, 0))[0]
            lost = source - got
            print(f'{mode:<6} rate {rate:>4g} load {load:>5}: rc {r["rc"]}, /rig/accel '
                  f'{got} of {source} ({lost} missing, loss record {f.get("lost_total")}), '
                  f'twin RTF {r["twin_rtf"]:.3f}, CPU '
                  + ', '.join(f'{k} {v:.1f}' for k, v in r['cpu_s'].items())
                  + f' (total {r["cpu_total_s"]:.1f} s in {r["wall_s"]:.1f} s wall)', flush=True)
            if r['rc'] != 0 or lost != 0:
                break
            best[mode] = rate
    print('highest replay rate with 0 lost: ' + ', '.join(f'{m} {v}' for m, v in best.items())
          + f'; load average at end: {load_average()}')
    return 0


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(',')]


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--foxglove-client', action='store_true',
                    help='run the lab with --foxglove and attach one client to every channel')
    ap.add_argument('--sweep', action='store_true', help='both process modes at --rates')
    ap.add_argument('--replay-ceiling', action='store_true',
                    help='highest lab --replay --rate with 0 lost, per mode')
    ap.add_argument('--modes', type=lambda t: t.split(','), default=['single', 'multi'])
    ap.add_argument('--rates', type=_floats, default=[1000.0, 2000.0, 5000.0, 10000.0])
    ap.add_argument('--replay-rates', type=_floats, default=[1.0, 1.5, 2.0, 3.0, 4.0, 6.0])
    ap.add_argument('--sigterm-at', type=float, default=0.0,
                    help='with --sweep: SIGTERM the accept/refuse runs this many s after '
                    'the profile began')
    ap.add_argument('--stop-at', type=float, default=5.0,
                    help='with --sweep: the stop runs (capacity check off) get SIGTERM this '
                    'many s after the profile began (0: no stop runs)')
    ap.add_argument('--capacity-check', choices=('auto', 'on', 'off'), default='auto')
    args = ap.parse_args()
    isolate_ros(150, 50)
    if args.sweep:
        return sweep(args)
    if args.replay_ceiling:
        return replay_ceiling(args)
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from drill_twin.nodes.messages import message_class
    from drill_twin.nodes.runtime import spin_until
    from drill_twin.recording.reader import iter_messages
    from drill_twin.recording.summary import summary

    tmp = Path(tempfile.mkdtemp(prefix='bench_lab_'))
    rec = tmp / 'lab.mcap'
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_lab_counter', context=ctx)
    got: dict[str, list[int]] = {t: [] for t in PER_SAMPLE}
    qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    for topic, name in PER_SAMPLE.items():
        node.create_subscription(message_class(name), topic,
                                 lambda m, t=topic: got[t].append(_stamp(m)), qos)
    executor = EventsExecutor(context=ctx)
    executor.add_node(node)
    stop = threading.Event()
    th = threading.Thread(target=spin_until, args=(executor, stop.is_set), daemon=True)
    th.start()
    cmd = [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--duration', str(args.duration),
           '--speed-rpm', '100', '--record', str(rec), '--no-report']
    fox = None
    if args.foxglove_client:
        port = foxglove_port()
        cmd += ['--foxglove', str(port)]
        fox = threading.Thread(target=attach_client, args=(port, args.duration + 60, stop),
                               daemon=True)
        fox.start()
    t0 = time.monotonic()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = run_cmd(cmd, timeout=args.duration + 120)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    stop.set()
    if fox is not None:
        fox.join(10)
    th.join(2)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    if proc.rc != 0:
        print(proc.out[-2000:], proc.err[-2000:])
        return 1
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    print(f'lab: {args.duration:g} s profile, {wall:.1f} s wall, CPU {cpu / wall:.2f} s/s '
          f'(lab process, all threads)')
    print(f'{"topic":<22} {"expected":>9} {"recorded":>9} {"received":>9} {"lost":>5}')
    total_lost = 0
    for topic in PER_SAMPLE:
        recorded = np.array([_stamp(m) for *_, m in iter_messages(rec, [topic])])
        mine = np.array(sorted(got[topic]))
        lo = max(recorded[0], mine[0]) if mine.size else recorded[0]
        hi = min(recorded[-1], mine[-1]) if mine.size else recorded[-1]
        expected = int((hi - lo) // 1_000_000) + 1
        r = int(np.sum((recorded >= lo) & (recorded <= hi)))
        g = int(np.sum((mine >= lo) & (mine <= hi)))
        total_lost += expected - r
        print(f'{topic:<22} {expected:>9} {r:>9} {g:>9} {expected - r:>5}')
    for prefix in ('rig', 'twin'):
        rtf, late = [], []
        for *_, m in iter_messages(rec, [f'/{prefix}/performance']):
            kv = {v.key: float(v.value) for v in m.status[0].values}
            rtf.append(kv['real_time_factor'])
            late.append(kv['latency_worst_s'])
        rtf = rtf[1:] or rtf
        print(f'{prefix}: real-time factor median {np.median(rtf):.4f} (min {min(rtf):.4f}), '
              f'worst output latency {1e3 * max(late):.1f} ms over {len(late)} windows')
    if args.foxglove_client:
        shown = ', '.join(f'{t} {n}' for t, n in sorted(FOXGLOVE_RECEIVED.items())
                          if t in TOPICS)
        print(f'Foxglove client attached: {sum(FOXGLOVE_RECEIVED.values())} messages over '
              f'{len(FOXGLOVE_RECEIVED)} channels ({shown})')
    info = summary(rec)
    print(f'recording: {info["message_count"]} messages, {os.path.getsize(rec) / 1e6:.1f} MB, '
          f'indexed {info["indexed"]}; total lost {total_lost}')
    return 0 if total_lost == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
