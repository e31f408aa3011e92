"""Recorder throughput per executor: published vs recorded per topic, CPU (one run each).

The live lab's streams (7 topics at ``--rate`` plus /drive/state at rate/10, or all at
full rate with ``--all-fast``), published in 10 ms batches to the recorder, either in its
own process (``separate``) or composed with the publisher (``same``); per executor the
messages/s published, recorded and lost, and the recorder's CPU-s per wall-s.
Run: ``python bench/bench_recorder.py [--duration 10] [--rate 1000]
[--executors events,single,multi] [--modes separate,same] [--all-fast]``.
Figures: ``bench/README.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

from common import arg_parser, forget, isolate_ros, popen
from drill_twin.contract import TOPICS

#: topic -> (type, rate factor): every contract topic the lab publishes
STREAMS = {t: (name, 0.1 if t == '/drive/state' else 1.0)
           for t, name in TOPICS.items() if t != '/drive/command'}
TICK_S = 0.01


def _message(cls):
    msg = cls()
    name = cls.__name__
    if name == 'Imu':
        msg.header.frame_id = 'stator'
        msg.orientation_covariance[0] = -1.0
        msg.angular_velocity_covariance[0] = -1.0
        msg.linear_acceleration_covariance = [4e-4, 0.0, 0.0, 0.0, 4e-4, 0.0, 0.0, 0.0, 1e9]
    elif name == 'JointState':
        msg.name = ['rotor_x', 'rotor_y', 'rotor_twist']
        msg.position = [1e-3, 2e-3, 1e-4]
        msg.velocity = [0.1, 0.2, 0.0]
        msg.effort = [0.0, 0.0, 0.01]
    else:
        msg.header.frame_id = 'stator'
    return msg


class Publisher:
    """Publishers of every stream and a catch-up batching clock."""

    def __init__(self, node, rate: float, all_fast: bool) -> None:
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        from drill_twin.nodes.messages import message_class
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=500,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.rates = {t: rate * (1.0 if all_fast else f) for t, (_, f) in STREAMS.items()}
        self.pubs = {t: node.create_publisher(message_class(spec), t, qos)
                     for t, (spec, _) in STREAMS.items()}
        self.msgs = {t: _message(message_class(spec)) for t, (spec, _) in STREAMS.items()}
        self.sent = dict.fromkeys(STREAMS, 0)
        self.t0 = None

    def matched(self, n: int = 1) -> bool:
        return all(p.get_subscription_count() >= n for p in self.pubs.values())

    def tick(self) -> None:
        now = time.monotonic()
        if self.t0 is None:
            self.t0 = now
        elapsed = now - self.t0
        stamp = time.time_ns()
        sec, nsec = divmod(stamp, 1_000_000_000)
        for topic, pub in self.pubs.items():
            due = int(elapsed * self.rates[topic]) + 1 - self.sent[topic]
            msg = self.msgs[topic]
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            for _ in range(due):
                pub.publish(msg)
            self.sent[topic] += max(0, due)


# -- child: a bare publisher process -----------------------------------------------------
def publisher_child(rate: float, duration: float, all_fast: bool) -> None:
    import rclpy
    from rclpy.node import Node
    rclpy.init()
    node = Node('bench_recorder_publisher')
    pub = Publisher(node, rate, all_fast)
    deadline = time.monotonic() + 30
    while not pub.matched() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)                                 # let every writer/reader pair match
    print('READY', flush=True)
    t_end = time.monotonic() + duration
    next_tick = time.monotonic()
    while time.monotonic() < t_end:
        pub.tick()
        next_tick += TICK_S
        time.sleep(max(0.0, next_tick - time.monotonic()))
    time.sleep(1.0)                                 # reliable: let the reader catch up
    print('SENT ' + json.dumps(pub.sent), flush=True)
    node.destroy_node()
    rclpy.shutdown()


# -- set-ups ------------------------------------------------------------------------------
def run_separate(kind: str, args, path: str) -> dict:
    import psutil
    topics = '[' + ','.join(STREAMS) + ']'
    rec = popen(
        [sys.executable, '-m', 'drill_twin.nodes.recorder', '--executor', kind,
         '--ros-args', '-p', f'output:={path}', '-p', f'topics:={topics}',
         '-p', 'discovery_period:=0.2', '--log-level', 'warn'],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pub = popen(
        [sys.executable, __file__, '--child-publisher', '--rate', str(args.rate),
         '--duration', str(args.duration)] + (['--all-fast'] if args.all_fast else []),
        stdout=subprocess.PIPE, text=True)
    proc = psutil.Process(rec.pid)
    sent = None
    cpu0 = t0 = None
    for line in pub.stdout:
        if line.startswith('READY'):
            c = proc.cpu_times()
            cpu0, t0 = c.user + c.system, time.monotonic()
        elif line.startswith('SENT '):
            sent = json.loads(line[5:])
    pub.wait()
    c = proc.cpu_times()
    cpu = (c.user + c.system - cpu0) / (time.monotonic() - t0) if t0 else float('nan')
    rec.send_signal(signal.SIGINT)
    try:
        _, err = rec.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        rec.kill()
        _, err = rec.communicate()
        print(f'  recorder did not stop on SIGINT: {err[-300:]}')
    forget(rec)
    forget(pub)
    return {'sent': sent or {}, 'cpu': cpu}


def run_same(kind: str, args, path: str) -> dict:
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from drill_twin.nodes.runtime import make_executor, spin_until
    from drill_twin.nodes.recorder import RecorderNode
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['bench', '--ros-args', '--log-level', 'warn'])
    node = Node('bench_recorder_publisher', context=ctx)
    pub = Publisher(node, args.rate, args.all_fast)
    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter('output', value=path), Parameter('topics', value=list(STREAMS))])
    ex = make_executor(kind, context=ctx)
    ex.add_node(node)
    ex.add_node(rec)
    spin_until(ex, pub.matched, timeout=10.0, slice_s=0.05)
    timer = node.create_timer(TICK_S, pub.tick)
    cpu0, t0 = time.process_time(), time.monotonic()
    spin_until(ex, timeout=args.duration, slice_s=0.05)
    node.destroy_timer(timer)
    cpu = (time.process_time() - cpu0) / (time.monotonic() - t0)
    spin_until(ex, timeout=2.0, slice_s=0.05)   # drain
    rec.close()
    ex.shutdown()
    rec.destroy_node()
    node.destroy_node()
    ctx.try_shutdown()
    return {'sent': dict(pub.sent), 'cpu': cpu}


def report(kind: str, mode: str, result: dict, path: str, duration: float) -> None:
    from drill_twin.recording.summary import summary
    info = summary(path)
    recorded = {t: v['count'] for t, v in info['topics'].items()}
    sent = result['sent']
    total_sent = sum(sent.values())
    total_rec = sum(recorded.get(t, 0) for t in sent)
    print(f'{kind:>7} {mode:>9}: {total_sent / duration:7.0f} msg/s published, '
          f'{total_rec}/{total_sent} recorded, lost {total_sent - total_rec} '
          f'({100 * (total_sent - total_rec) / max(1, total_sent):.2f} %), '
          f'CPU {result["cpu"]:.2f} CPU-s/s{"" if info["indexed"] else " (NOT INDEXED)"}')
    for topic in sent:
        lost = sent[topic] - recorded.get(topic, 0)
        if lost:
            print(f'{"":19}{topic:<22} sent {sent[topic]:6d} recorded '
                  f'{recorded.get(topic, 0):6d} lost {lost}')


def main() -> None:
    ap = arg_parser(__doc__)
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--executors', default='events,single,multi')
    ap.add_argument('--modes', default='separate,same')
    ap.add_argument('--all-fast', action='store_true')
    ap.add_argument('--child-publisher', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args()
    isolate_ros(101, 100)
    if args.child_publisher:
        publisher_child(args.rate, args.duration, args.all_fast)
        return
    n_fast = 8 if args.all_fast else 7
    print(f'{n_fast} topics at {args.rate:g} Hz'
          + ('' if args.all_fast else f' + /drive/state at {args.rate / 10:g} Hz')
          + f', {args.duration:g} s, {os.cpu_count()} CPUs, ROS_DOMAIN_ID='
          f'{os.environ["ROS_DOMAIN_ID"]}')
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes.split(','):
            for kind in args.executors.split(','):
                path = os.path.join(tmp, f'{mode}_{kind}.mcap')
                run = run_separate if mode == 'separate' else run_same
                result = run(kind, args, path)
                report(kind, mode, result, path, args.duration)


if __name__ == '__main__':
    main()
