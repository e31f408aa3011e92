"""The live lab composed in one process, per executor: delivery, real time, CPU (one run).

Per executor (``events``, ``single``, ``multi``) a child process composes the drive, rig,
sensors and twin at 100 rpm while this process subscribes and counts every topic over a
window of stamps: messages/s, delivered fraction, twin real-time factor, worst latency,
overruns, CPU. Run: ``python bench/bench_nodes.py [--duration 10]
[--executors events,single,multi] [--sub-qos reliable|best_effort] [--tick-rate 50]``.
Figures: ``bench/README.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from common import arg_parser, isolate_ros, popen
from drill_twin.contract import SAMPLES_TOPIC, TOPICS as CONTRACT_TOPICS
from drill_twin.contract.stamps import join_ns, stamp_to_ns

#: every contract topic the composed lab publishes, and the rig's sample blocks
TOPICS = {t: name for t, name in CONTRACT_TOPICS.items() if t != '/drive/command'}
TOPICS[SAMPLES_TOPIC.name] = SAMPLES_TOPIC.type


def _stamp_of(topic: str, msg) -> int:
    if topic == SAMPLES_TOPIC.name:   # stamp of the block's first sample
        from drill_twin.nodes.messages import sample_columns
        sec, nsec = sample_columns(msg, ('t_sec', 't_nsec'))[0]
        return join_ns(int(sec), int(nsec))
    return stamp_to_ns(msg.header.stamp)


# -- child: the composed lab -----------------------------------------------------------
def child(executor_kind: str, duration: float, out_path: str, tick_rate: float) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float64

    from drill_twin.nodes.runtime import close_nodes, make_executor, spin_until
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
            topic = pub.topic_name
            if topic in TOPICS:
                pub.publish = counting(topic, pub.publish)
                pubs[topic] = pub
    helper = rclpy.create_node('bench_helper', context=ctx)
    cmd = helper.create_publisher(Float64, 'drive/command', 10)
    ex = make_executor(executor_kind, ctx)
    for node in nodes + [helper]:
        ex.add_node(node)

    def spin(seconds):
        spin_until(ex, timeout=seconds, slice_s=0.2)

    spin_until(ex, lambda: all(p.get_subscription_count() > 0 for p in pubs.values())
               and cmd.get_subscription_count() > 0, timeout=15.0)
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

    from drill_twin.nodes.messages import message_class
    from drill_twin.nodes.runtime import make_executor, spin_until

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_counter', context=ctx)
    rel = ReliabilityPolicy.RELIABLE if sub_qos == 'reliable' else ReliabilityPolicy.BEST_EFFORT
    stamps: dict[str, list[int]] = {t: [] for t in TOPICS}
    for topic, spec in TOPICS.items():
        node.create_subscription(
            message_class(spec), topic,
            lambda m, t=topic: stamps[t].append(_stamp_of(t, m)),
            QoSProfile(depth=1000, reliability=rel))
    ex = make_executor('events', ctx)
    ex.add_node(node)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / 'child.json'
        proc = popen([sys.executable, __file__, '--child', executor_kind,
                      '--duration', str(duration), '--out', str(out),
                      '--tick-rate', str(tick_rate)])
        c0 = time.process_time()
        w0 = time.monotonic()
        spin_until(ex, lambda: proc.poll() is not None, slice_s=0.2)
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
    ap = arg_parser(__doc__)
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
    isolate_ros(215, 17)  # a safe range
    results = [measure(kind, args.duration, args.sub_qos, args.tick_rate)
               for kind in args.executors.split(',')]
    report(results, args.duration, args.sub_qos, args.tick_rate)


if __name__ == '__main__':
    main()
