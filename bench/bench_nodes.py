"""The live lab composed in one process, per executor: delivery, real-time, CPU (one run).

For each executor (``events`` = rclpy.experimental.EventsExecutor, ``single``,
``multi``) a child process composes servo_drive + rig + accelerometer + strain_gauge +
twin in one executor, commands 100 rpm and runs ``--duration`` s. This process is the
separate subscriber (an EventsExecutor node, like the recorder would be) and counts
every message of every topic. Counted: messages whose stamp falls inside the measured
window, on both sides, so discovery and shutdown do not blur the numbers.

Printed per executor: messages/s published, delivered fraction per topic (subscriber
QoS ``--sub-qos``), twin real-time factor (model s / wall s over the window), worst
output latency and overruns, and the CPU time of the lab process per wall second.

Run: ``python bench/bench_nodes.py [--duration 10] [--executors events,single,multi]
[--sub-qos reliable|best_effort] [--tick-rate 50]``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TOPICS = {
    'drive/state': 'sensor_msgs.msg:JointState',
    'rig/samples': 'std_msgs.msg:Float64MultiArray',
    'rig/truth': 'sensor_msgs.msg:JointState',
    'rig/accel': 'sensor_msgs.msg:Imu',
    'rig/torque': 'geometry_msgs.msg:WrenchStamped',
    'twin/state': 'sensor_msgs.msg:JointState',
    'twin/accel': 'sensor_msgs.msg:Imu',
    'twin/mud_force': 'geometry_msgs.msg:WrenchStamped',
    'twin/contact_force': 'geometry_msgs.msg:WrenchStamped',
}


def _msg_type(spec: str):
    import importlib
    mod, name = spec.split(':')
    return getattr(importlib.import_module(mod), name)


def _stamp_of(topic: str, msg) -> int:
    if topic == 'rig/samples':   # stamp of the block's first sample
        return int(msg.data[0]) * 1_000_000_000 + int(msg.data[1])
    s = msg.header.stamp
    return s.sec * 1_000_000_000 + s.nanosec


# -- child: the composed lab -----------------------------------------------------------
def child(executor_kind: str, duration: float, out_path: str, tick_rate: float) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.task import Future
    from std_msgs.msg import Float64

    from drill_twin.nodes.runtime import close_nodes, make_executor
    from drill_twin.nodes.rig import RigNode
    from drill_twin.nodes.sensors import AccelerometerNode, StrainGaugeNode
    from drill_twin.nodes.servo_drive import ServoDriveNode
    from drill_twin.nodes.twin import TwinNode

    ctx = Context()
    rclpy.init(context=ctx)
    drive = ServoDriveNode(context=ctx, parameter_overrides=[
        Parameter('enabled_on_start', value=True)])
    tick = [Parameter('tick_rate', value=float(tick_rate))]
    rig = RigNode(context=ctx, parameter_overrides=tick)
    twin = TwinNode(context=ctx, parameter_overrides=tick)
    nodes = [drive, rig, AccelerometerNode(context=ctx), StrainGaugeNode(context=ctx), twin]
    window = {'t0': None, 't1': None}
    counts: dict[str, int] = {}

    def counting(topic, publish):
        def wrapped(msg):
            t0, t1 = window['t0'], window['t1']
            if t0 is not None and t0 <= _stamp_of(topic, msg) < t1:
                counts[topic] = counts.get(topic, 0) + 1
            publish(msg)
        return wrapped

    pubs = {}
    for node in nodes:
        for pub in node.publishers:
            topic = pub.topic_name.lstrip('/')
            if topic in TOPICS:
                pub.publish = counting(topic, pub.publish)
                pubs[topic] = pub
    helper = rclpy.create_node('bench_helper', context=ctx)
    cmd = helper.create_publisher(Float64, 'drive/command', 10)
    ex = make_executor(executor_kind, ctx)
    for node in nodes + [helper]:
        ex.add_node(node)
    never = Future()

    def spin(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ex.spin_until_future_complete(never, timeout_sec=min(0.2, end - time.monotonic()))

    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and not (
            all(p.get_subscription_count() > 0 for p in pubs.values())
            and cmd.get_subscription_count() > 0):
        spin(0.1)
    cmd.publish(Float64(data=10.472))
    spin(2.0)  # run-up under way, discovery settled
    clock = helper.get_clock()
    t0 = clock.now().nanoseconds
    window.update(t0=t0, t1=t0 + int(duration * 1e9))
    m0, c0, w0 = twin.model_time_ns, time.process_time(), time.monotonic()
    worst_latency, perf = 0.0, []
    while clock.now().nanoseconds < window['t1']:
        spin(1.0)
        p = twin.performance()
        perf.append(p)
        worst_latency = max(worst_latency, p['latency_worst_s'])
    wall, cpu = time.monotonic() - w0, time.process_time() - c0
    m1 = twin.model_time_ns
    spin(1.0)  # let the tail of the window drain
    result = {
        'executor': executor_kind, 'window': [window['t0'], window['t1']],
        'published': counts, 'wall_s': wall, 'cpu_s': cpu,
        'twin_rtf': (m1 - m0) / 1e9 / wall, 'twin_worst_latency_s': worst_latency,
        'twin_overruns': twin.stats.overruns, 'twin_skips': twin.stats.skips,
        'rig_overruns': rig.stats.overruns, 'rig_skips': rig.stats.skips,
        'twin_compute_speedup': min(p['compute_speedup'] for p in perf if p['compute_speedup'])
        if any(p['compute_speedup'] for p in perf) else 0.0,
    }
    Path(out_path).write_text(json.dumps(result))
    close_nodes(nodes + [helper], ex)
    rclpy.try_shutdown(context=ctx)


# -- parent: the separate subscriber ---------------------------------------------------
def measure(executor_kind: str, duration: float, sub_qos: str, tick_rate: float) -> dict:
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from drill_twin.nodes.runtime import make_executor

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_counter', context=ctx)
    rel = ReliabilityPolicy.RELIABLE if sub_qos == 'reliable' else ReliabilityPolicy.BEST_EFFORT
    stamps: dict[str, list[int]] = {t: [] for t in TOPICS}
    for topic, spec in TOPICS.items():
        node.create_subscription(
            _msg_type(spec), topic,
            lambda m, t=topic: stamps[t].append(_stamp_of(t, m)),
            QoSProfile(depth=1000, reliability=rel))
    ex = make_executor('events', ctx)
    ex.add_node(node)
    from rclpy.task import Future
    never = Future()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / 'child.json'
        proc = subprocess.Popen([sys.executable, __file__, '--child', executor_kind,
                                 '--duration', str(duration), '--out', str(out),
                                 '--tick-rate', str(tick_rate)])
        c0 = time.process_time()
        w0 = time.monotonic()
        while proc.poll() is None:
            ex.spin_until_future_complete(never, timeout_sec=0.2)
        sub_cpu = (time.process_time() - c0) / (time.monotonic() - w0)
        if proc.returncode != 0 or not out.exists():
            raise SystemExit(f'lab child ({executor_kind}) failed: {proc.returncode}')
        result = json.loads(out.read_text())
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    t0, t1 = result['window']
    result['received'] = {t: sum(1 for s in v if t0 <= s < t1) for t, v in stamps.items()}
    result['subscriber_cpu'] = sub_cpu
    return result


def report(results: list[dict], duration: float, sub_qos: str, tick_rate: float) -> None:
    print(f'\nlab composed in one process, {duration:g} s window, rig/twin tick '
          f'{tick_rate:g} Hz, subscriber in another process (EventsExecutor, {sub_qos}); '
          f'{os.cpu_count()} CPUs')
    head = f'{"topic":22s}' + ''.join(f'{r["executor"]:>24s}' for r in results)
    print(head + '\n' + f'{"":22s}' + ''.join(f'{"pub/s  delivered":>24s}' for _ in results))
    for topic in TOPICS:
        row = f'{topic:22s}'
        for r in results:
            pub = r['published'].get(topic, 0)
            rec = r['received'].get(topic, 0)
            frac = f'{100 * rec / pub:.2f} %' if pub else '-'
            row += f'{pub / duration:>12.0f}{frac:>12s}'
        print(row)
    total = [sum(r['published'].values()) / duration for r in results]
    print(f'{"all topics, msg/s":22s}' + ''.join(f'{t:>24.0f}' for t in total))
    lines = [('lab CPU, s per s', lambda r: f'{r["cpu_s"] / r["wall_s"]:.2f}'),
             ('subscriber CPU, s/s', lambda r: f'{r["subscriber_cpu"]:.2f}'),
             ('twin real-time factor', lambda r: f'{r["twin_rtf"]:.3f}'),
             ('twin worst latency, ms', lambda r: f'{1e3 * r["twin_worst_latency_s"]:.1f}'),
             ('twin overruns / skips', lambda r: f'{r["twin_overruns"]} / {r["twin_skips"]}'),
             ('rig overruns / skips', lambda r: f'{r["rig_overruns"]} / {r["rig_skips"]}'),
             ('twin compute speed-up', lambda r: f'{r["twin_compute_speedup"]:.1f}x')]
    for label, fn in lines:
        print(f'{label:22s}' + ''.join(f'{fn(r):>24s}' for r in results))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=10.0, help='measured window, s')
    ap.add_argument('--executors', default='events,single,multi')
    ap.add_argument('--sub-qos', choices=('reliable', 'best_effort'), default='reliable')
    ap.add_argument('--tick-rate', type=float, default=50.0, help='rig/twin tick_rate, Hz')
    ap.add_argument('--child', help=argparse.SUPPRESS)
    ap.add_argument('--out', help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.duration, args.out, args.tick_rate)
        return
    os.environ.setdefault('ROS_DOMAIN_ID', str(215 + os.getpid() % 17))  # a safe range
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    results = [measure(kind, args.duration, args.sub_qos, args.tick_rate)
               for kind in args.executors.split(',')]
    report(results, args.duration, args.sub_qos, args.tick_rate)


if __name__ == '__main__':
    main()
