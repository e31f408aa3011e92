"""``drill-twin lab`` at the default rates: delivery, recording, real time, CPU (one run).

Runs the lab as a child process while a separate subscriber counts every per-sample topic;
per topic, over the stamps both saw: expected (1 ms grid), recorded, received, lost;
the twin's and rig's real-time factor and worst latency; the lab's CPU per wall second.
With ``--foxglove-client`` the lab also runs its Foxglove bridge and a WebSocket client
(test/foxglove_client.py) subscribes to every channel: the recorder must still lose nothing.
Run: ``python bench/bench_lab.py [--duration 60] [--foxglove-client]``. Figures:
``bench/README.md``.
"""
from __future__ import annotations

import os
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import arg_parser, isolate_ros, run_cmd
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


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--foxglove-client', action='store_true',
                    help='run the lab with --foxglove and attach one client to every channel')
    args = ap.parse_args()
    isolate_ros(150, 50)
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
