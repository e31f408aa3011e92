"""Nodes killed with SIGKILL and restarted reconnect, and the drive's service answers.

The executables run as separate processes (as under a supervisor); the test's own node is
their peer: it calls ``/drive/enable`` and listens to the nodes' outputs. The operator
node's enable call is bounded and retried (a call sent to a dead server is never answered),
and the drive's start-up check is shorter with the package's Fast DDS profile.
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


@pytest.mark.slow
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


def test_the_operator_retries_an_enable_call_a_dead_server_took(lab):
    """An enable call sent while only a server that never answers is there (a drive killed
    less than a lease ago) is dropped after 1 s and sent again: the next server answers."""
    import rclpy
    from rclpy.context import Context
    from std_srvs.srv import SetBool
    from drill_twin.model.profile import SpeedProfile
    from drill_twin.nodes.operator import OperatorNode

    ctx = Context()
    rclpy.init(context=ctx)
    dead = rclpy.create_node('dead_drive', context=ctx)   # never spun: never answers
    dead.create_service(SetBool, '/drive/enable', lambda req, resp: resp)
    operator = lab.add(OperatorNode, profile=SpeedProfile.constant(1.0), duration=60.0)
    try:
        assert lab.spin_until(lambda: operator._pending is not None, 20.0), \
            'the operator never saw the first server'
        lab.spin_for(0.3)
    finally:
        dead.destroy_node()
        rclpy.try_shutdown(context=ctx)
    calls = []

    def on_enable(request, response):
        calls.append(request.data)
        response.success = True
        return response
    server = lab.probe('servo_drive')
    server.create_service(SetBool, '/drive/enable', on_enable)
    assert lab.spin_until(lambda: operator.enabled, 20.0), \
        'the operator waits forever for the call the first server took'
    assert calls and all(calls)


def test_the_drive_check_keeps_its_watch_time_with_the_package_profile(monkeypatch):
    """Our profile's 0.5 s announcements do not make the other drive announce sooner: a
    drive with Fast DDS's defaults (3 s) was missed by a 2 s watch (test_access)."""
    from drill_twin.nodes import access
    from drill_twin.nodes.runtime import profile_path
    monkeypatch.delenv(access.CHECK_ENV, raising=False)
    monkeypatch.delenv('FASTDDS_DEFAULT_PROFILES_FILE', raising=False)
    monkeypatch.delenv('RMW_IMPLEMENTATION', raising=False)
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', str(profile_path()))
    assert access.check_time() == access.DISCOVERY_WAIT
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', '/etc/my_profile.xml')
    assert access.check_time() == access.DISCOVERY_WAIT
    monkeypatch.setenv(access.CHECK_ENV, '0.5')
    assert access.check_time() == 0.5


def udp_sockets(pid: int) -> list[str]:
    """Local addresses (ip:port) of the UDP sockets process ``pid`` holds (/proc/net/udp)."""
    inodes = set()
    for fd in Path(f'/proc/{pid}/fd').iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith('socket:['):
            inodes.add(target[8:-1])
    found = []
    for line in Path('/proc/net/udp').read_text().splitlines()[1:]:
        cols = line.split()
        if cols[9] in inodes:
            ip_hex, port_hex = cols[1].split(':')
            ip = '.'.join(str(int(ip_hex[i:i + 2], 16)) for i in (6, 4, 2, 0))
            found.append(f'{ip}:{int(port_hex, 16)}')
    return found


@pytest.mark.slow
def test_the_nodes_talk_over_loopback_udp_without_shared_memory(ros_context, procs,
                                                                 tmp_path, monkeypatch):
    """With the package's profile (discovery range LOCALHOST, the lab's): a rig process
    maps no Fast DDS shared-memory segment, every UDP socket it holds is bound to
    127.0.0.1, and its /rig/samples reach this process (whose participant is rmw's own
    LOCALHOST one, shared memory included: the two meet over UDP)."""
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray
    from drill_twin.nodes.qos import STATE_QOS
    from drill_twin.nodes.runtime import make_executor
    for var in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE',
                'DRILL_TWIN_DDS_SETUP', 'FASTDDS_BUILTIN_TRANSPORTS', 'ROS_STATIC_PEERS'):
        monkeypatch.delenv(var, raising=False)
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'    # conftest
    node = Node('transport_probe', context=ros_context)
    executor = make_executor('events', ros_context)
    executor.add_node(node)
    got = []
    node.create_subscription(Float64MultiArray, '/rig/samples',
                             lambda m: got.append(time.monotonic()), STATE_QOS)
    try:
        procs.append(start('rig', tmp_path, 0))
        assert spin_until(executor, lambda: len(got) > 50, 60.0), \
            'no /rig/samples from the rig process'
        pid = procs[0].pid
        maps = Path(f'/proc/{pid}/maps').read_text()
        shm = [ln for ln in maps.splitlines() if '/dev/shm/fastrtps' in ln]
        assert not shm, shm[:5]
        sockets = udp_sockets(pid)
        assert sockets and all(s.startswith('127.0.0.1:') for s in sockets), sockets
    finally:
        executor.shutdown()
        node.destroy_node()


HANG_SCRIPT = """
import sys, time
from rclpy.node import Node
from drill_twin.nodes.runtime import run_nodes

done = []

class Stuck(Node):
    def __init__(self):
        super().__init__('stuck_14r')
        self.t0 = time.monotonic()
        self.create_timer(0.2 if sys.argv[1] == 'hang' else 0.002, self.tick)

    def tick(self):
        if sys.argv[1] == 'hang':
            time.sleep(60)             # one call that does not return in time
        elif sys.argv[1] == 'busy':    # 6 s of callbacks always ready, 3 ms each
            t = time.monotonic()
            while time.monotonic() - t < 0.003:
                pass
            if t - self.t0 > 6.0:
                done.append(1)

sys.exit(run_nodes([Stuck], ['stuck'], prog='stuck', until=lambda: bool(done)))
"""


@pytest.mark.parametrize('mode', ['hang', 'busy'])
def test_a_node_hung_in_one_call_exits_for_its_supervisor(tmp_path, mode):
    """DRILL_TWIN_HANG_TIMEOUT=2: a callback stuck in one call ends the process with
    status 1 and one line naming the call; 6 s of callbacks always ready (an overloaded
    node) are left alone."""
    script = tmp_path / 'stuck.py'
    script.write_text(HANG_SCRIPT)
    env = dict(os.environ, DRILL_TWIN_HANG_TIMEOUT='2')
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, str(script), mode], env=env, capture_output=True,
                         text=True, timeout=120)
    took = time.monotonic() - t0
    if mode == 'hang':
        assert run.returncode == 1, run.stderr
        lines = [ln for ln in run.stderr.splitlines() if 'inside one call' in ln]
        assert len(lines) == 1 and '(tick, ' in lines[0], run.stderr
        assert took < 50, took    # not the 60 s sleep: the watchdog ended it
    else:
        assert run.returncode == 0 and 'inside one call' not in run.stderr, run.stderr
        assert took >= 6.0


def test_the_hang_timeout_is_checked(monkeypatch):
    from drill_twin.errors import ConfigError
    from drill_twin.nodes.runtime import DEFAULT_HANG_TIMEOUT, HANG_ENV, hang_timeout
    monkeypatch.delenv(HANG_ENV, raising=False)
    assert hang_timeout() == DEFAULT_HANG_TIMEOUT
    monkeypatch.setenv(HANG_ENV, '0')
    assert hang_timeout() == 0.0
    for bad in ('-1', 'soon', '1e9'):
        monkeypatch.setenv(HANG_ENV, bad)
        with pytest.raises(ConfigError, match=HANG_ENV):
            hang_timeout()


def test_a_stopped_node_is_not_taken_for_a_hung_one(tmp_path):
    """SIGSTOP for 4 s (twice the timeout), SIGCONT, SIGINT: a clean exit, no hang line."""
    script = tmp_path / 'stuck.py'
    script.write_text(HANG_SCRIPT)
    env = dict(os.environ, DRILL_TWIN_HANG_TIMEOUT='2')
    proc = subprocess.Popen([sys.executable, str(script), 'idle'], env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(8.0)                       # imports, init, spinning
        proc.send_signal(signal.SIGSTOP)
        time.sleep(4.0)
        proc.send_signal(signal.SIGCONT)
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and 'inside one call' not in err, err
