"""`drill-twin lab` at the default rates: delivery, recording, real time, CPU (one run).

Runs ``drill-twin lab --duration D --speed-rpm 100 --record FILE --no-report`` as a child
process while this process subscribes (separately, EventsExecutor, reliable) to every
per-sample topic and counts what it receives. Then, per topic, over the window of stamps
that both this subscriber and the recorder saw:

* expected: samples on the 1 ms DAQ grid in that window (what was published);
* recorded: messages in the MCAP file; received: messages this subscriber got;
* lost = expected - recorded (target 0).

Also printed: the twin's and the rig's real-time factor and worst output latency (from
their ``*/performance`` diagnostics in the recording) and the CPU time of the lab process
per wall second (from its rusage).

Run: ``python bench/bench_lab.py [--duration 60]``.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

PER_SAMPLE = {
    '/rig/accel': ('sensor_msgs.msg', 'Imu'),
    '/rig/torque': ('geometry_msgs.msg', 'WrenchStamped'),
    '/rig/truth': ('sensor_msgs.msg', 'JointState'),
    '/twin/state': ('sensor_msgs.msg', 'JointState'),
    '/twin/accel': ('sensor_msgs.msg', 'Imu'),
    '/twin/mud_force': ('geometry_msgs.msg', 'WrenchStamped'),
    '/twin/contact_force': ('geometry_msgs.msg', 'WrenchStamped'),
}


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=60.0)
    args = ap.parse_args()
    os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 50))
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from drill_twin.recording.reader import iter_messages
    from drill_twin.recording.summary import summary

    tmp = Path(tempfile.mkdtemp(prefix='bench_lab_'))
    rec = tmp / 'lab.mcap'
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_lab_counter', context=ctx)
    got: dict[str, list[int]] = {t: [] for t in PER_SAMPLE}
    qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    for topic, (mod, name) in PER_SAMPLE.items():
        cls = getattr(__import__(mod, fromlist=[name]), name)
        node.create_subscription(cls, topic, lambda m, t=topic: got[t].append(_stamp(m)), qos)
    executor = EventsExecutor(context=ctx)
    executor.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        from rclpy.task import Future
        never = Future()
        while not stop.is_set():
            executor.spin_until_future_complete(never, timeout_sec=0.1)

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    cmd = [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--duration', str(args.duration),
           '--speed-rpm', '100', '--record', str(rec), '--no-report']
    t0 = time.monotonic()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.duration + 120)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    stop.set()
    th.join(2)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    if proc.returncode != 0:
        print(proc.stdout[-2000:], proc.stderr[-2000:])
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
    info = summary(rec)
    print(f'recording: {info["message_count"]} messages, {os.path.getsize(rec) / 1e6:.1f} MB, '
          f'indexed {info["indexed"]}; total lost {total_lost}')
    return 0 if total_lost == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
