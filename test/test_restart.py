"""Nodes killed with SIGKILL and restarted reconnect, and the drive's service answers.

The executables run as separate processes (as under a supervisor); the test's own node is
their peer: it calls ``/drive/enable`` and listens to the nodes' outputs.
"""
from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

from conftest import spin_until

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
PARAMS = Path(__file__).resolve().parents[1] / 'config' / 'lab.yaml'


def start(name: str, tmp_path: Path, k: int) -> subprocess.Popen:
    log = open(tmp_path / f'{name}.{k}.log', 'wb')
    return subprocess.Popen([str(BIN / name), '--ros-args', '--params-file', str(PARAMS)],
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ),
                            start_new_session=True)


def kill(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)


@pytest.fixture
def procs():
    running: list[subprocess.Popen] = []
    yield running
    for p in running:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    for p in running:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def test_killed_drive_and_rig_reconnect(ros_context, procs, tmp_path):
    """3 x SIGKILL + restart of the drive, then of the rig, with both running.

    Drive: the killed server leaves the client's graph within 5 s, the first
    ``/drive/enable`` call made once ``wait_for_service`` returns is answered, and the
    restarted drive's state arrives. Rig: the restarted rig's samples arrive and its
    performance report says it hears the drive.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import SetBool
    from drill_twin.nodes.qos import STATE_QOS
    from drill_twin.nodes.runtime import make_executor

    node = Node('restart_probe', context=ros_context)
    executor = make_executor('events', ros_context)
    executor.add_node(node)
    got = {'state': [], 'samples': [], 'perf': []}
    node.create_subscription(JointState, '/drive/state',
                             lambda m: got['state'].append(time.monotonic()), STATE_QOS)
    node.create_subscription(Float64MultiArray, '/rig/samples',
                             lambda m: got['samples'].append(time.monotonic()), STATE_QOS)

    def on_perf(msg) -> None:
        values = {kv.key: kv.value for kv in msg.status[0].values} if msg.status else {}
        got['perf'].append((time.monotonic(), float(values.get('drive_stale', 'nan'))))
    node.create_subscription(DiagnosticArray, '/rig/performance', on_perf, STATE_QOS)
    client = node.create_client(SetBool, '/drive/enable')
    try:
        procs.append(start('servo_drive', tmp_path, 0))
        procs.append(start('rig', tmp_path, 0))
        assert spin_until(executor, lambda: got['state'] and got['samples'], 60.0), \
            'the lab did not come up'
        for k in range(1, 4):
            kill(procs[0])
            t_kill = time.monotonic()
            assert spin_until(executor, lambda: not client.service_is_ready(), 5.0), \
                f'restart {k}: the killed drive still serves /drive/enable after 5 s'
            gone = time.monotonic() - t_kill
            procs[0] = start('servo_drive', tmp_path, k)
            t0 = time.monotonic()
            assert spin_until(executor, client.service_is_ready, 30.0)
            future = client.call_async(SetBool.Request(data=False))
            assert spin_until(executor, future.done, 3.0), \
                f'restart {k}: the first /drive/enable call was not answered ' \
                f'(dead server gone after {gone:.1f} s)'
            assert spin_until(executor, lambda: got['state'][-1] > t0, 5.0), \
                f'restart {k}: no /drive/state from the restarted drive'
        for k in range(1, 4):
            kill(procs[1])
            procs[1] = start('rig', tmp_path, k)
            t0 = time.monotonic()
            assert spin_until(executor, lambda: got['samples'][-1] > t0, 30.0), \
                f'restart {k}: no /rig/samples from the restarted rig'
            t_up = got['samples'][-1]
            assert spin_until(executor, lambda: any(
                t > t_up + 1.5 and stale == 0.0 for t, stale in got['perf']), 10.0), \
                f'restart {k}: the restarted rig does not hear the drive'
    finally:
        executor.shutdown()
        node.destroy_node()
