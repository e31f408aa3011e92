"""Foxglove bridge: CPU added per client and end-to-end latency (one run, side by side).

A publisher in this process sends ``/rig/accel`` (Imu, header stamp = publish time) at
1 kHz; the bridge runs as its own process (``foxglove_bridge``); 0, 1 and 2 WebSocket
clients (test/foxglove_client.py) subscribe in turn. Per phase: the bridge process's CPU
per wall second (from /proc) and, per client, the median and p99 of receive time minus
the publish stamp. Run: ``python bench/bench_foxglove.py [--seconds 10]``.
"""
from __future__ import annotations

import os
from pathlib import Path
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from common import arg_parser, isolate_ros, killpg, popen

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'test'))
from foxglove_client import FoxgloveClient  # noqa: E402


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument('--seconds', type=float, default=10.0, help='length of each phase, s')
    args = ap.parse_args()
    isolate_ros(200, 50)
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rosbags.typesys import get_typestore, Stores
    from sensor_msgs.msg import Imu

    from drill_twin.nodes.qos import stream_qos
    from drill_twin.nodes.runtime import spin_until
    store = get_typestore(Stores.ROS2_JAZZY)
    port = free_port()
    bridge = popen([sys.executable, '-m', 'drill_twin.nodes.foxglove_bridge', '--ros-args',
                    '-p', f'port:={port}', '--log-level', 'warn'],
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_foxglove_pub', context=ctx)
    pub = node.create_publisher(Imu, '/rig/accel', stream_qos(1000.0))
    msg = Imu()
    msg.header.frame_id = 'stator'
    published = [0]

    def tick() -> None:
        published[0] += 1
        t = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 1_000_000_000)
        pub.publish(msg)
    node.create_timer(0.001, tick)
    executor = EventsExecutor(context=ctx)
    executor.add_node(node)
    stop = threading.Event()
    th = threading.Thread(target=spin_until, args=(executor, stop.is_set), daemon=True)
    th.start()
    clients: list[FoxgloveClient] = []
    try:
        def connect() -> FoxgloveClient | None:
            try:
                return FoxgloveClient(port)
            except OSError:
                return None
        probe = None
        end = time.monotonic() + 30
        while probe is None and bridge.poll() is None and time.monotonic() < end:
            probe = connect()
            time.sleep(0.2)
        if probe is None:
            print('the bridge did not start')
            return 1
        time.sleep(1.0)
        print(f'bridge pid {bridge.pid}, 1 kHz /rig/accel, phases of {args.seconds:g} s')
        print(f'{"clients":>7} {"published/s":>12} {"bridge CPU s/s":>15} '
              f'{"received %":>13} {"latency median ms":>18} {"p99 ms":>7}')
        for n in (0, 1, 2):
            while len(clients) < n:
                c = FoxgloveClient(port)
                c.wait(lambda c=c: '/rig/accel' in c.channels, 10)
                c.subscribe('/rig/accel')
                clients.append(c)
            time.sleep(1.0)
            for c in clients:
                c.messages.clear()
            c0, t0, p0 = cpu_s(bridge.pid), time.monotonic(), published[0]
            time.sleep(args.seconds)
            cpu = (cpu_s(bridge.pid) - c0) / (time.monotonic() - t0)
            sent = published[0] - p0
            lat, rates = [], []
            for c in clients:
                got = list(c.messages.get('/rig/accel', []))
                rates.append(100.0 * len(got) / max(sent, 1))
                for recv_ns, _, payload in got:
                    m = store.deserialize_cdr(payload, 'sensor_msgs/msg/Imu')
                    lat.append((recv_ns - (m.header.stamp.sec * 1_000_000_000
                                           + m.header.stamp.nanosec)) * 1e-6)
            med = f'{np.median(lat):.2f}' if lat else '-'
            p99 = f'{np.percentile(lat, 99):.2f}' if lat else '-'
            rate = ' / '.join(f'{r:.1f}' for r in rates) or '-'
            print(f'{n:>7} {sent / args.seconds:>12.0f} {cpu:>15.3f} {rate:>13} {med:>18} '
                  f'{p99:>7}')
    finally:
        for c in clients:
            c.close()
        if probe is not None:
            probe.close()
        killpg(bridge, signal.SIGINT)
        bridge.wait(10)
        stop.set()
        th.join(2)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return 0


if __name__ == '__main__':
    sys.exit(main())
