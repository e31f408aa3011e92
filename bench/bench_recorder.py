"""Recorder throughput per executor: published vs recorded per topic, CPU (one run each).

The live lab's streams (7 topics at ``--rate`` plus /drive/state at rate/10, or all at
full rate with ``--all-fast``), published in 10 ms batches to the recorder, either in its
own process (``separate``) or composed with the publisher (``same``); per executor the
messages/s published, recorded and lost, and the recorder's CPU-s per wall-s.
Run: ``python bench/bench_recorder.py [--duration 10] [--rate 1000]
[--executors events,single,multi] [--modes separate,same] [--all-fast]
[--engines direct,mcap] [--history fixed,lab,SECONDS] [--runs N]``; ``--breakdown [--burst N]
[--repeats N]``: CPU per message of each stage of the recorder's path, in one process.
Figures: ``bench/README.md``.
"""
from __future__ import annotations

import argparse
import inspect
import itertools
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time

from common import arg_parser, forget, isolate_ros, load_average, popen
from drill_twin.contract import TOPICS
from drill_twin.recording.writer import ENGINES

#: topic -> (type, rate factor): every contract topic the lab publishes
STREAMS = {t: (name, 0.1 if t == '/drive/state' else 1.0)
           for t, name in TOPICS.items() if t != '/drive/command'}
TICK_S = 0.01


#: ``--history``: 'fixed' = KEEP_LAST 500 at the publishers and the recorder's default
#: ``queue_depth`` (1000) whatever the rate (the bench before 2026-12-24); 'lab' = what the
#: lab's publishers offer (``stream_qos``: 2 s of samples, at most 10 000) and a recorder
#: queue of as much; a number = that many seconds of samples at both ends; 'P/R' = P s at
#: the publishers, R s at the recorder
def _depths(history: str, rate: float) -> tuple[int, int]:
    """(publisher KEEP_LAST depth, recorder queue_depth) of a stream at ``rate``."""
    from drill_twin.nodes.qos import stream_qos
    if history == 'fixed':
        return 500, 1000
    if history == 'lab':
        return stream_qos(rate).depth, stream_qos(rate).depth
    pub, _, rec = history.partition('/')
    return tuple(max(10, int(rate * float(x))) for x in (pub, rec or pub))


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

    def __init__(self, node, rate: float, all_fast: bool, history: str = 'lab') -> None:
        from drill_twin.nodes.messages import message_class
        from drill_twin.nodes.qos import reliable
        self.rates = {t: rate * (1.0 if all_fast else f) for t, (_, f) in STREAMS.items()}
        self.pubs = {t: node.create_publisher(
            message_class(spec), t, reliable(_depths(history, self.rates[t])[0]))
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
def publisher_child(rate: float, duration: float, all_fast: bool, history: str) -> None:
    import rclpy
    from rclpy.node import Node
    rclpy.init()
    node = Node('bench_recorder_publisher')
    pub = Publisher(node, rate, all_fast, history)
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
def _queue_depth(args, history: str) -> int:
    return _depths(history, args.rate)[1]


def run_separate(kind: str, args, path: str, engine: str, history: str) -> dict:
    import psutil
    topics = '[' + ','.join(STREAMS) + ']'
    rec = popen(
        [sys.executable, '-m', 'drill_twin.nodes.recorder', '--executor', kind,
         '--ros-args', '-p', f'output:={path}', '-p', f'topics:={topics}',
         '-p', 'discovery_period:=0.2', '-p', f'writer_engine:={engine}',
         '-p', f'queue_depth:={_queue_depth(args, history)}', '--log-level', 'warn'],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pub = popen(
        [sys.executable, __file__, '--child-publisher', '--rate', str(args.rate),
         '--duration', str(args.duration), '--history', history]
        + (['--all-fast'] if args.all_fast else []),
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
    cpu_s = c.user + c.system - cpu0 if t0 else float('nan')
    cpu = cpu_s / (time.monotonic() - t0) if t0 else float('nan')
    rec.send_signal(signal.SIGINT)
    try:
        _, err = rec.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        rec.kill()
        _, err = rec.communicate()
        print(f'  recorder did not stop on SIGINT: {err[-300:]}')
    forget(rec)
    forget(pub)
    return {'sent': sent or {}, 'cpu': cpu, 'cpu_s': cpu_s}


def run_same(kind: str, args, path: str, engine: str, history: str) -> dict:
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from drill_twin.nodes.runtime import make_executor, spin_until
    from drill_twin.nodes.recorder import RecorderNode
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['bench', '--ros-args', '--log-level', 'warn'])
    node = Node('bench_recorder_publisher', context=ctx)
    pub = Publisher(node, args.rate, args.all_fast, history)
    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter('output', value=path), Parameter('topics', value=list(STREAMS)),
        Parameter('writer_engine', value=engine),
        Parameter('queue_depth', value=_queue_depth(args, history))])
    ex = make_executor(kind, context=ctx)
    ex.add_node(node)
    ex.add_node(rec)
    spin_until(ex, pub.matched, timeout=10.0, slice_s=0.05)
    timer = node.create_timer(TICK_S, pub.tick)
    cpu0, t0 = time.process_time(), time.monotonic()
    spin_until(ex, timeout=args.duration, slice_s=0.05)
    node.destroy_timer(timer)
    cpu_s = time.process_time() - cpu0
    cpu = cpu_s / (time.monotonic() - t0)
    spin_until(ex, timeout=2.0, slice_s=0.05)   # drain
    rec.close()
    ex.shutdown()
    rec.destroy_node()
    node.destroy_node()
    ctx.try_shutdown()
    return {'sent': dict(pub.sent), 'cpu': cpu, 'cpu_s': cpu_s}


# -- per-message cost, one process --------------------------------------------------------
class _Count:
    """A raw subscription callback that only counts (the executor's own cost)."""

    __signature__ = inspect.Signature([
        inspect.Parameter('msg', inspect.Parameter.POSITIONAL_ONLY),
        inspect.Parameter('info', inspect.Parameter.POSITIONAL_ONLY)])

    def __init__(self) -> None:
        self.n = 0

    def __call__(self, msg, info=None) -> None:
        self.n += 1


def breakdown(args) -> None:
    """CPU per message of each stage of the recorder's path, medians of ``--repeats``.

    The messages are published first (``--burst`` per stream, all streams at full rate)
    into reliable KEEP_LAST subscriptions deep enough to hold them, then taken: CPU time of
    this process (all threads) over the take, per message. Stages: ``take_pending`` in a
    loop (rclpy's C take: bytes + info dict), an executor dispatching to a counting
    callback, the recorder node (executor + callback + writer) per writer engine, and the
    recorder's callback and writer called directly with the same bytes and info (no rclpy).
    """
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from drill_twin.nodes.messages import message_class
    from drill_twin.nodes.recorder import RecorderNode
    from drill_twin.nodes.runtime import make_executor, spin_until, take_pending
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['bench', '--ros-args', '--log-level', 'warn'])
    n = args.burst
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=n,
                     reliability=ReliabilityPolicy.RELIABLE)
    msgs = {t: _message(message_class(spec)) for t, (spec, _) in STREAMS.items()}
    total = n * len(STREAMS)
    print(f'{len(STREAMS)} streams x {n} messages per take, median of {args.repeats}; '
          f'CPU us per message (this process, all threads); load {load_average()}')

    class Burst:
        """A fresh publisher node per stage (no state carried between stages)."""

        def __init__(self) -> None:
            self.node = Node('bench_recorder_publisher', context=ctx)
            self.pubs = {t: self.node.create_publisher(message_class(spec), t, qos)
                         for t, (spec, _) in STREAMS.items()}

        def __call__(self) -> None:
            for topic, pub in self.pubs.items():
                for _ in range(n):
                    pub.publish(msgs[topic])
            time.sleep(0.5)

        def matched(self) -> bool:
            return all(p.get_subscription_count() >= 1 for p in self.pubs.values())

    def measure(take) -> tuple:
        c0, t0 = time.process_time(), time.perf_counter()
        got = take()
        return ((time.process_time() - c0) / max(got, 1) * 1e6,
                (time.perf_counter() - t0) / max(got, 1) * 1e6, got)

    def with_subs(kind):
        sub_node = Node('bench_recorder_subscriber', context=ctx)
        counters = [_Count() for _ in STREAMS]
        subs = [sub_node.create_subscription(message_class(STREAMS[t][0]), t, c, qos,
                                             raw=True) for t, c in zip(STREAMS, counters)]
        burst = Burst()
        ex = make_executor('single', context=ctx)
        ex.add_node(burst.node)
        ex.add_node(sub_node)
        spin_until(ex, lambda: burst.matched() and all(
            s.get_publisher_count() >= 1 for s in subs), timeout=10.0, slice_s=0.05)
        ex.shutdown()
        burst()
        if kind == 'take':
            def take():
                got = 0
                for sub in subs:
                    while take_pending(sub) is not None:
                        got += 1
                return got
        else:
            ex = make_executor(kind, context=ctx)
            ex.add_node(sub_node)

            def take():
                spin_until(ex, lambda: sum(c.n for c in counters) >= total, timeout=60,
                           slice_s=0.2)
                return sum(c.n for c in counters)
        out = measure(take)
        if kind != 'take':
            ex.shutdown()
        sub_node.destroy_node()
        burst.node.destroy_node()
        return out

    def recorder(kind, engine, path):
        """A recorder subscribed to every stream, each subscription matched."""
        rec = RecorderNode(context=ctx, parameter_overrides=[
            Parameter('output', value=path), Parameter('overwrite', value=True),
            Parameter('topics', value=list(STREAMS)), Parameter('queue_depth', value=n),
            Parameter('writer_engine', value=engine)])
        burst = Burst()
        ex = make_executor(kind, context=ctx)
        ex.add_node(rec)
        ex.add_node(burst.node)
        spin_until(ex, lambda: len(rec.recorded_topics) == len(STREAMS) and burst.matched()
                   and all(s.get_publisher_count() >= 1 for s in rec.subscriptions),
                   timeout=10.0, slice_s=0.05)
        ex.remove_node(burst.node)
        return rec, ex, burst

    def measure_and_close(take, rec, ex, burst):
        out = measure(take)
        rec.close()
        ex.shutdown()
        rec.destroy_node()
        burst.node.destroy_node()
        return out

    def with_recorder(kind, engine, path):
        rec, ex, burst = recorder(kind, engine, path)
        burst()

        def take():
            spin_until(ex, lambda: sum(rec.message_counts.values()) >= total, timeout=60,
                       slice_s=0.2)
            return sum(rec.message_counts.values())
        return measure_and_close(take, rec, ex, burst)

    def direct(engine, path):
        """The recorder's callbacks + writer without rclpy: the same bytes and info dicts."""
        from rclpy.serialization import serialize_message
        rec, ex, burst = recorder('events', engine, path)
        calls = []
        stamp = time.time_ns()
        for sub in rec.subscriptions:
            data = serialize_message(msgs[sub.topic_name])
            calls += [(sub.callback, data, {'source_timestamp': stamp + i,
                                            'publication_sequence_number': i + 1})
                      for i in range(1, n + 1)]

        def take():
            for cb, data, info in calls:
                cb(data, info)
            return len(calls)
        return measure_and_close(take, rec, ex, burst)

    stages = [('take_pending loop (C take)', lambda p: with_subs('take')),
              ('events executor, counting callback', lambda p: with_subs('events')),
              ('single executor, counting callback', lambda p: with_subs('single'))]
    for engine in ENGINES:
        stages += [(f'recorder node, events, {engine} writer',
                    lambda p, e=engine: with_recorder('events', e, p)),
                   (f'recorder callback+writer only, {engine}',
                    lambda p, e=engine: direct(e, p))]
    results: dict = {name: [] for name, _ in stages}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):   # interleaved: drift and load affect all alike
            for i, (name, fn) in enumerate(stages):
                results[name].append(fn(os.path.join(tmp, f'{i}.mcap')))
    base = None
    print(f'{"stage":<44} {"CPU us/msg":>10} {"wall us/msg":>11} {"msgs":>7} '
          f'{"1-core ceiling msg/s":>21}')
    for name, rows in results.items():
        cpu = statistics.median(r[0] for r in rows)
        wall = statistics.median(r[1] for r in rows)
        got = min(r[2] for r in rows)
        base = base or cpu
        print(f'{name:<44} {cpu:>10.2f} {wall:>11.2f} {got:>7d} {1e6 / cpu:>21,.0f}')
    print(f'load average after: {load_average()}')
    if any(min(r[2] for r in rows) < total for name, rows in results.items()
           if 'only' not in name):
        print(f'WARNING: a stage took fewer than the {total} messages published '
              '(a DDS queue overflowed: lower --burst)')
    ctx.try_shutdown()


def report(kind: str, mode: str, result: dict, path: str, duration: float,
           engine: str, history: str) -> None:
    from drill_twin.recording.summary import summary
    info = summary(path)
    recorded = {t: v['count'] for t, v in info['topics'].items()}
    sent = result['sent']
    total_sent = sum(sent.values())
    total_rec = sum(recorded.get(t, 0) for t in sent)
    print(f'{kind:>7} {mode:>9} {engine:>6} history {history:>5}: '
          f'{total_sent / duration:7.0f} msg/s published, '
          f'{total_rec}/{total_sent} recorded, lost {total_sent - total_rec} '
          f'({100 * (total_sent - total_rec) / max(1, total_sent):.2f} %), '
          f'CPU {result["cpu"]:.2f} CPU-s/s, {1e6 * result["cpu_s"] / max(1, total_rec):.1f} '
          f'CPU-us per recorded message{"" if info["indexed"] else " (NOT INDEXED)"}')
    loss = info.get('loss') or {}
    for topic in sent:
        lost = sent[topic] - recorded.get(topic, 0)
        if lost:
            gaps = (loss.get(topic) or {}).get('lost', '?')
            print(f'{"":26}{topic:<22} sent {sent[topic]:6d} recorded '
                  f'{recorded.get(topic, 0):6d} lost {lost} (sequence gaps the recorder '
                  f'counted: {gaps})')


def main() -> None:
    ap = arg_parser(__doc__)
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--executors', default='events,single,multi')
    ap.add_argument('--modes', default='separate,same')
    ap.add_argument('--engines', default='direct',
                    help='recorder writer engines, e.g. direct,mcap (interleaved per repeat)')
    ap.add_argument('--runs', type=int, default=1,
                    help='repeat every set-up this many times (interleaved)')
    ap.add_argument('--all-fast', action='store_true')
    ap.add_argument('--history', default='lab',
                    help='comma list of publisher/recorder history depths, interleaved: '
                    "'fixed' (500 / 1000 messages), 'lab' (the lab's 2 s), seconds, or "
                    "P/R (seconds at the publishers / at the recorder)")
    ap.add_argument('--breakdown', action='store_true',
                    help='CPU per message of each stage, one process (no rate test)')
    ap.add_argument('--burst', type=int, default=3000,
                    help='--breakdown: messages per stream per take')
    ap.add_argument('--repeats', type=int, default=3, help='--breakdown: repeats')
    ap.add_argument('--child-publisher', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args()
    isolate_ros(101, 100)
    if args.child_publisher:
        publisher_child(args.rate, args.duration, args.all_fast, args.history)
        return
    if args.breakdown:
        breakdown(args)
        return
    n_fast = len(STREAMS) if args.all_fast else len(STREAMS) - 1
    print(f'{n_fast} topics at {args.rate:g} Hz'
          + ('' if args.all_fast else f' + /drive/state at {args.rate / 10:g} Hz')
          + f', {args.duration:g} s, {os.cpu_count()} CPUs, ROS_DOMAIN_ID='
          f'{os.environ["ROS_DOMAIN_ID"]}')
    print(f'load average at start: {load_average()}')
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for mode in args.modes.split(','):
                for kind in args.executors.split(','):
                    for engine, history in itertools.product(args.engines.split(','),
                                                             args.history.split(',')):
                        tag = history.replace('/', '-')
                        path = os.path.join(tmp, f'{mode}_{kind}_{engine}_{tag}_{i}.mcap')
                        run = run_separate if mode == 'separate' else run_same
                        result = run(kind, args, path, engine, history)
                        report(kind, mode, result, path, args.duration, engine, history)
    print(f'load average at end: {load_average()}')


if __name__ == '__main__':
    main()
