"""Safety of the servo drive over ROS (issue "Reliability and safety", item 1).

Enable, refusals, limits under a command flood, watchdog (on by default), e-stop latch,
parameter and service misuse, shutdown by SIGTERM / SIGINT / a failing callback of the
``servo_drive`` executable, and the DDS isolation the lab relies on.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import rclpy

from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Empty, Float64, String  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from drill_twin.contract.stamps import stamp_to_ns  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode, WATCHDOG_DEFAULT  # noqa: E402

VMAX, AMAX = 31.416, 10.0
#: relative slack on the acceleration limit: the stamps and the control step come from the
#: same clock reading, so only float rounding separates them
SLACK = 1e-6
EXE = Path(sys.executable).with_name('servo_drive')


class Probe:
    """Test side of a drive (in-process or another process): command, services, states."""

    def __init__(self, lab, name: str = 'safety_probe'):
        self.lab = lab
        self.node = lab.probe(name)
        self.states: list[tuple[int, float, float]] = []
        qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(JointState, 'drive/state', self._on_state, qos)
        self.cmd = self.node.create_publisher(Float64, 'drive/command', 10)
        self.enable_cli = self.node.create_client(SetBool, 'drive/enable')
        self.estop_cli = self.node.create_client(Trigger, 'drive/estop')
        self.reset_cli = self.node.create_client(Trigger, 'drive/reset')
        self.params_cli = self.node.create_client(SetParameters, '/servo_drive/set_parameters')

    def _on_state(self, msg: JointState) -> None:
        self.states.append((stamp_to_ns(msg.header.stamp), msg.position[0], msg.velocity[0]))

    def enable(self, on: bool = True, timeout: float = 5.0):
        return self.lab.call(self.enable_cli, SetBool.Request(data=on), timeout)

    def estop(self):
        return self.lab.call(self.estop_cli, Trigger.Request())

    def reset(self):
        return self.lab.call(self.reset_cli, Trigger.Request())

    def set_param(self, name: str, **value):
        msg = ParameterMsg(name=name, value=ParameterValue(**value))
        (result,) = self.lab.call(self.params_cli,
                                  SetParameters.Request(parameters=[msg])).results
        return result

    def speed(self) -> float:
        return self.states[-1][2] if self.states else math.nan

    def wait_for_drive(self, timeout: float = 5.0) -> None:
        assert self.lab.spin_until(
            lambda: self.cmd.get_subscription_count() > 0 and len(self.states) > 2, timeout)


def accelerations(states) -> list[float]:
    """|d omega / dt| between successive states (rad/s^2)."""
    return [abs(w1 - w0) / ((t1 - t0) / 1e9)
            for (t0, _, w0), (t1, _, w1) in zip(states, states[1:])]


@pytest.fixture
def drive_lab(lab):
    drive = lab.add(ServoDriveNode)
    probe = Probe(lab)
    probe.wait_for_drive()
    return lab, drive, probe


# -- enable, refusals, limits ---------------------------------------------------------------
def test_starts_disabled_and_moves_only_after_an_explicit_enable(drive_lab):
    lab, drive, probe = drive_lab
    assert not drive.controller.enabled
    probe.cmd.publish(Float64(data=3.0))
    assert lab.spin_until(lambda: drive.rejected == 1, 2.0)
    lab.spin_for(0.3)
    assert probe.speed() == 0.0 and drive.controller.target == 0.0
    assert probe.enable().success
    probe.cmd.publish(Float64(data=3.0))
    assert lab.spin_until(lambda: probe.speed() > 2.9, 3.0)


def test_a_flood_of_alternating_max_commands_never_breaks_the_limits(drive_lab):
    """±max_speed at 1 kHz for 2 s: /drive/state never accelerates beyond the ramp limit."""
    lab, drive, probe = drive_lab
    assert probe.enable().success
    sent = [0]

    def flood():
        sent[0] += 1
        probe.cmd.publish(Float64(data=VMAX if sent[0] % 2 else -VMAX))

    timer = probe.node.create_timer(0.001, flood)
    n0 = len(probe.states)
    lab.spin_for(2.0)
    timer.cancel()
    states = probe.states[n0:]
    assert len(states) > 150 and sent[0] > 500
    assert drive.controller.accepted > 300           # the flood did reach the drive
    acc = accelerations(states)
    assert max(acc) <= AMAX * (1 + SLACK), max(acc)
    assert max(abs(w) for _, _, w in states) <= VMAX
    assert max(acc) > 0.5 * AMAX                      # it did try: the ramp was in use


def test_refused_commands_do_not_feed_the_watchdog(drive_lab):
    lab, drive, probe = drive_lab
    assert probe.set_param('watchdog_timeout', type=ParameterType.PARAMETER_DOUBLE,
                           double_value=0.5).successful
    assert probe.enable().success
    probe.cmd.publish(Float64(data=2.0))
    assert lab.spin_until(lambda: probe.speed() > 1.9, 3.0)
    garbage = iter([math.nan, 50.0, math.inf, -40.0] * 1000)
    timer = probe.node.create_timer(0.01, lambda: probe.cmd.publish(Float64(data=next(garbage))))
    assert lab.spin_until(lambda: drive.controller.watchdog_tripped, 2.0)
    assert lab.spin_until(lambda: abs(probe.speed()) < 1e-3, 3.0)
    timer.cancel()
    assert drive.rejected > 20 and drive.controller.accepted == 1


def test_the_watchdog_is_on_by_default_and_stops_a_silent_command_stream(drive_lab):
    lab, drive, probe = drive_lab
    assert drive.params['watchdog_timeout'] == WATCHDOG_DEFAULT > 0.0
    assert drive.controller.watchdog_timeout == WATCHDOG_DEFAULT
    assert probe.enable().success
    probe.cmd.publish(Float64(data=2.0))             # once, then silence
    t0 = time.monotonic()
    assert lab.spin_until(lambda: probe.speed() > 1.9, 3.0)
    assert lab.spin_until(lambda: drive.controller.watchdog_tripped, WATCHDOG_DEFAULT + 2.0)
    assert time.monotonic() - t0 >= WATCHDOG_DEFAULT - 0.1
    assert lab.spin_until(lambda: abs(probe.speed()) < 1e-3, 3.0)
    assert drive.controller.enabled                  # ramped to zero, still enabled


def test_estop_latches_through_commands_enable_and_reset(drive_lab):
    lab, drive, probe = drive_lab
    assert probe.enable().success
    probe.cmd.publish(Float64(data=6.0))
    assert lab.spin_until(lambda: probe.speed() > 5.9, 3.0)
    n0 = len(probe.states)
    assert probe.estop().success
    probe.cmd.publish(Float64(data=6.0))
    assert lab.spin_until(lambda: drive.rejected >= 1, 2.0)
    assert not probe.enable().success
    assert lab.spin_until(lambda: abs(probe.speed()) < 1e-3, 3.0)
    assert max(accelerations(probe.states[n0:])) <= AMAX * (1 + SLACK)
    assert probe.reset().success
    assert not drive.controller.enabled and not drive.controller.estopped
    probe.cmd.publish(Float64(data=1.0))             # reset does not re-enable
    assert lab.spin_until(lambda: drive.rejected >= 2, 2.0)
    lab.spin_for(0.2)
    assert abs(probe.speed()) < 1e-3


def test_parameter_and_service_misuse_is_refused_naming_the_key(drive_lab):
    lab, drive, probe = drive_lab
    before = (drive.controller.max_speed, drive.controller.max_acceleration)
    cases = [
        ('drive.max_speed', dict(type=ParameterType.PARAMETER_STRING, string_value='fast')),
        ('drive.max_speed', dict(type=ParameterType.PARAMETER_INTEGER, integer_value=20)),
        ('drive.max_speed', dict(type=ParameterType.PARAMETER_NOT_SET)),
        ('drive.max_speed', dict(type=ParameterType.PARAMETER_DOUBLE, double_value=math.inf)),
        ('drive.max_acceleration', dict(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                        double_value_array=[1.0, 2.0])),
        ('drive.max_acceleration', dict(type=ParameterType.PARAMETER_DOUBLE,
                                        double_value=math.nan)),
        ('watchdog_timeout', dict(type=ParameterType.PARAMETER_BOOL, bool_value=False)),
        ('enabled_on_start', dict(type=ParameterType.PARAMETER_BOOL, bool_value=True)),
        ('use_sim_time', dict(type=ParameterType.PARAMETER_BOOL, bool_value=True)),
        ('drive.no_such_limit', dict(type=ParameterType.PARAMETER_DOUBLE, double_value=1.0)),
    ]
    for name, value in cases:
        result = probe.set_param(name, **value)
        assert not result.successful, (name, value)
        assert name in result.reason, (name, result.reason)
    assert (drive.controller.max_speed, drive.controller.max_acceleration) == before
    assert drive.params['watchdog_timeout'] == WATCHDOG_DEFAULT
    assert not drive.get_parameter('use_sim_time').value
    assert not drive.controller.enabled
    # the control loop still runs on the wall clock: the drive keeps publishing and moving
    assert probe.enable().success
    probe.cmd.publish(Float64(data=1.0))
    assert lab.spin_until(lambda: probe.speed() > 0.99, 3.0)


def test_another_message_type_on_the_command_topic_never_arrives(drive_lab):
    """std_msgs/String on /drive/command, from another participant: DDS matches nothing.

    (Within one participant Fast DDS even refuses to create such a publisher.)
    """
    lab, drive, probe = drive_lab
    assert probe.enable().success
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        wrong = Node('wrong_type', context=ctx).create_publisher(String, '/drive/command', 10)
        for _ in range(30):
            wrong.publish(String(data='31.4'))
            lab.spin_for(0.05)
        assert wrong.get_subscription_count() == 0  # no subscriber of that type matched
        assert probe.cmd.get_subscription_count() == 1
    finally:
        rclpy.try_shutdown(context=ctx)
    assert drive.controller.accepted == drive.rejected == 0
    assert probe.speed() == 0.0


# -- shutdown of the executable ---------------------------------------------------------------
FAULTY = textwrap.dedent('''
    import sys
    from std_msgs.msg import Empty
    from drill_twin.nodes.runtime import run_nodes
    from drill_twin.nodes.servo_drive import ServoDriveNode

    class FaultyDrive(ServoDriveNode):
        """The real drive plus a callback that fails on demand."""

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.create_subscription(Empty, 'test/fault', self._fault, 10)

        def _fault(self, msg):
            raise RuntimeError('injected fault')

    sys.exit(run_nodes([FaultyDrive], sys.argv, prog='faulty_drive'))
''')


def run_to_speed(lab, tmp_path, cmd, speed: float = 5.0):
    """Start ``cmd``, enable it and bring it to ``speed``; returns (process, probe, log)."""
    log = open(tmp_path / 'drive.log', 'w+')
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    probe = Probe(lab, f'shutdown_probe_{proc.pid}')
    try:
        assert probe.enable_cli.wait_for_service(timeout_sec=20.0), 'drive did not start'
        probe.wait_for_drive(10.0)
        assert probe.enable(timeout=10.0).success
        feed = probe.node.create_timer(0.1, lambda: probe.cmd.publish(Float64(data=speed)))
        assert lab.spin_until(lambda: probe.speed() > speed - 0.01, 5.0)
        feed.cancel()
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, probe, log


def wait_exit(lab, proc, probe, timeout: float = 10.0) -> int:
    """Spin (collecting states) until the process exits; then collect the stragglers."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        lab.spin_for(0.05)
    if proc.poll() is None:
        proc.kill()
        pytest.fail('the drive process did not exit')
    lab.spin_for(0.5)
    return proc.returncode


def check_controlled_stop(probe, t_signal_ns: int) -> None:
    after = [s for s in probe.states if s[0] >= t_signal_ns - 20_000_000]
    assert probe.states[-1][2] == 0.0                       # final state: zero speed
    assert len(after) > 20                                  # it published while ramping
    acc = accelerations(after)
    assert max(acc) <= AMAX * (1 + SLACK), max(acc)          # a ramp, not a jump


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_the_executable_ramps_to_zero_and_exits_0_on_a_signal(lab, tmp_path, sig):
    assert EXE.exists(), EXE
    proc, probe, log = run_to_speed(lab, tmp_path, [str(EXE)])
    t_signal = probe.node.get_clock().now().nanoseconds
    proc.send_signal(sig)
    rc = wait_exit(lab, proc, probe)
    log.seek(0)
    output = log.read()
    assert rc == 0, output
    check_controlled_stop(probe, t_signal)
    assert 'controlled stop' in output and 'zero speed published' in output


def test_a_second_signal_cuts_the_controlled_stop_short(lab, tmp_path):
    proc, probe, log = run_to_speed(lab, tmp_path, [str(EXE)], speed=20.0)
    proc.send_signal(signal.SIGTERM)
    assert lab.spin_until(lambda: probe.speed() < 18.0, 3.0)  # the ramp (2 s) has begun
    proc.send_signal(signal.SIGTERM)
    assert wait_exit(lab, proc, probe) == 0
    assert probe.states[-1][2] == 0.0
    assert probe.states[-2][2] > 5.0                       # halted mid-ramp, not ramped out


def test_an_exception_in_a_callback_stops_the_drive_and_exits_1(lab, tmp_path):
    proc, probe, log = run_to_speed(lab, tmp_path, [sys.executable, '-c', FAULTY])
    fault = probe.node.create_publisher(Empty, 'test/fault', 10)
    assert lab.spin_until(lambda: fault.get_subscription_count() > 0, 5.0)
    t_fault = probe.node.get_clock().now().nanoseconds
    fault.publish(Empty())
    rc = wait_exit(lab, proc, probe)
    log.seek(0)
    output = log.read()
    assert rc == 1, output
    assert 'injected fault' in output
    check_controlled_stop(probe, t_fault)


# -- keeping the lab's DDS traffic local --------------------------------------------------------
def _discovers(monkeypatch, domains: tuple[int, int], ranges: tuple[str, str],
               wait: float = 2.0) -> bool:
    """Does a subscriber in context B discover a publisher in context A?"""
    contexts = []
    try:
        nodes = []
        for domain, rng in zip(domains, ranges):
            monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', rng)
            ctx = Context()
            rclpy.init(context=ctx, domain_id=domain)   # the range is read here
            contexts.append(ctx)
            nodes.append(Node(f'locality_{len(nodes)}', context=ctx))
        topic = f'/locality_{os.getpid()}'
        pub = nodes[0].create_publisher(Float64, topic, 10)
        nodes[1].create_subscription(Float64, topic, lambda _: None, 10)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and pub.get_subscription_count() == 0:
            time.sleep(0.05)
        return pub.get_subscription_count() > 0
    finally:
        for ctx in contexts:
            rclpy.try_shutdown(context=ctx)


def test_other_domain_ids_and_discovery_off_isolate_participants(monkeypatch):
    base = int(os.environ['ROS_DOMAIN_ID'])
    other = 1 + (base + 49) % 100
    assert _discovers(monkeypatch, (base, base), ('LOCALHOST', 'LOCALHOST'))  # control
    assert not _discovers(monkeypatch, (base, other), ('LOCALHOST', 'LOCALHOST'))
    assert not _discovers(monkeypatch, (base, base), ('OFF', 'LOCALHOST'))
