"""ServoDriveNode over ROS: commands, refusals, enable / e-stop services, shutdown."""
from __future__ import annotations

import math

import pytest
import rclpy

from rcl_interfaces.msg import Log  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from drill_twin.contract.stamps import stamp_to_ns  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode  # noqa: E402

AMAX = 10.0


class DriveProbe:
    """Test side of the drive: command publisher, state and /rosout recorders, clients."""

    def __init__(self, lab):
        self.lab = lab
        self.node = lab.probe('drive_probe')
        self.states: list[tuple[int, float, float, float]] = []
        self.logs: list[Log] = []
        self.node.create_subscription(JointState, 'drive/state', self._on_state, 100)
        rosout_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(Log, '/rosout', self.logs.append, rosout_qos)
        self.cmd = self.node.create_publisher(Float64, 'drive/command', 10)
        self.enable_cli = self.node.create_client(SetBool, 'drive/enable')
        self.estop_cli = self.node.create_client(Trigger, 'drive/estop')
        self.reset_cli = self.node.create_client(Trigger, 'drive/reset')

    def _on_state(self, msg: JointState) -> None:
        assert list(msg.name) == ['top_drive']
        self.states.append((stamp_to_ns(msg.header.stamp), msg.position[0], msg.velocity[0],
                            msg.effort[0]))

    def enable(self, on: bool = True):
        return self.lab.call(self.enable_cli, SetBool.Request(data=on))

    def estop(self):
        return self.lab.call(self.estop_cli, Trigger.Request())

    def reset(self):
        return self.lab.call(self.reset_cli, Trigger.Request())

    def command(self, value: float) -> None:
        self.cmd.publish(Float64(data=value))

    def wait_connected(self, drive) -> None:
        assert self.lab.spin_until(
            lambda: self.cmd.get_subscription_count() > 0 and len(self.states) > 2, 5.0)

    def speed(self) -> float:
        return self.states[-1][2]


@pytest.fixture
def drive_lab(lab):
    drive = lab.add(ServoDriveNode)
    probe = DriveProbe(lab)
    probe.wait_connected(drive)
    return lab, drive, probe


def test_speed_command_ramps_within_the_acceleration_limit(drive_lab):
    lab, drive, probe = drive_lab
    assert probe.enable().success
    probe.command(10.472)
    assert lab.spin_until(lambda: abs(probe.speed() - 10.472) < 1e-3, 3.0)
    moving = [s for s in probe.states if s[2] > 0]
    assert len(moving) > 50                        # ~1.1 s of ramp at 100 Hz
    # acceleration between successive states (stamped by the node clock)
    for (t0, _, w0, _), (t1, _, w1, _) in zip(moving, moving[1:]):
        assert (w1 - w0) / ((t1 - t0) / 1e9) <= AMAX * (1 + 1e-6)
        assert w1 >= w0 - 1e-12
    # the angle integrates the speed (trapezoid over the 10 ms states; curvature error small)
    (ta, pa, _, _), (_, pb, _, _) = moving[0], probe.states[-1]
    integral = sum((w0 + w1) / 2 * (t1 - t0) / 1e9
                   for (t0, _, w0, _), (t1, _, w1, _) in zip(probe.states, probe.states[1:])
                   if t0 >= ta)
    assert pb - pa == pytest.approx(integral, rel=1e-3)
    assert drive.controller.accepted == 1 and drive.rejected == 0


def test_out_of_range_and_nan_commands_are_refused_logged_and_state_kept(drive_lab):
    lab, drive, probe = drive_lab
    assert probe.enable().success
    probe.command(3.0)
    assert lab.spin_until(lambda: abs(probe.speed() - 3.0) < 1e-3, 3.0)
    probe.command(50.0)                            # above drive.max_speed = 31.416
    probe.command(math.nan)
    assert lab.spin_until(lambda: drive.rejected == 2, 2.0)
    lab.spin_for(0.3)
    assert drive.controller.target == 3.0
    assert abs(probe.speed() - 3.0) < 1e-6

    def warnings():
        return [m.msg for m in probe.logs if m.name == 'servo_drive' and m.level == Log.WARN]

    assert lab.spin_until(lambda: any('refused' in m for m in warnings()), 2.0)
    assert any('50 rad/s refused' in m and '31.416' in m for m in warnings()), warnings()


def test_commands_while_disabled_are_refused(drive_lab):
    lab, drive, probe = drive_lab
    probe.command(2.0)
    assert lab.spin_until(lambda: drive.rejected == 1, 2.0)
    lab.spin_for(0.2)
    assert probe.speed() == 0.0 and not drive.controller.enabled


def test_estop_latches_until_reset(drive_lab):
    lab, drive, probe = drive_lab
    assert probe.enable().success
    probe.command(5.0)
    assert lab.spin_until(lambda: probe.speed() > 4.9, 3.0)
    assert probe.estop().success
    assert lab.spin_until(lambda: abs(probe.speed()) < 1e-4, 3.0)
    response = probe.enable()
    assert not response.success and 'e-stop' in response.message
    probe.command(1.0)
    assert lab.spin_until(lambda: drive.rejected == 1, 2.0)
    lab.spin_for(0.2)
    assert abs(probe.speed()) < 1e-4 and drive.controller.estopped
    assert probe.reset().success
    assert not drive.controller.estopped and not drive.controller.enabled
    assert probe.enable().success
    probe.command(1.0)
    assert lab.spin_until(lambda: abs(probe.speed() - 1.0) < 1e-3, 3.0)


def test_watchdog_parameter_stops_a_silent_command_stream(drive_lab):
    lab, drive, probe = drive_lab
    result = drive.set_parameters([rclpy.parameter.Parameter('watchdog_timeout', value=0.3)])
    assert result[0].successful
    assert probe.enable().success
    probe.command(2.0)
    assert lab.spin_until(lambda: drive.controller.watchdog_tripped, 2.0)
    assert lab.spin_until(lambda: abs(probe.speed()) < 1e-3, 2.0)


def test_shutdown_disables_and_publishes_zero(drive_lab):
    lab, drive, probe = drive_lab
    assert probe.enable().success
    probe.command(4.0)
    assert lab.spin_until(lambda: probe.speed() > 3.9, 3.0)
    n = len(probe.states)
    drive.close()
    assert lab.spin_until(lambda: len(probe.states) > n, 2.0)
    lab.spin_for(0.2)
    assert len(probe.states) == n + 1 and probe.states[-1][2] == 0.0  # final, then silent
    assert not drive.controller.enabled


def test_a_late_control_tick_makes_up_the_missed_states_a_long_stall_is_counted(drive_lab):
    """/drive/state keeps its 100 Hz through a process stalled for 0.1 s (the states of
    the missed periods come late, stamped on the loop's grid, the ramp within its limit);
    a stall beyond MAX_CATCH_UP periods is skipped and counted instead."""
    import time
    from drill_twin.nodes.servo_drive import MAX_CATCH_UP
    lab, drive, probe = drive_lab
    assert probe.enable().success
    probe.command(10.0)
    assert lab.spin_until(lambda: probe.speed() > 1.0, 3.0)
    t_stall = probe.states[-1][0]
    time.sleep(0.1)                 # the executor (and the drive's timer) stalls
    lab.spin_for(0.3)
    after = [s for s in probe.states if s[0] >= t_stall]
    gaps = [(b[0] - a[0]) / 1e6 for a, b in zip(after, after[1:])]
    assert max(gaps) < 15.0, gaps   # ms: no hole in the 10 ms grid
    assert drive.periods_caught_up >= 8 and drive.periods_skipped == 0
    # ... and no more states than periods: a tick's own lateness is not a missed period
    span_periods = (after[-1][0] - after[0][0]) / 1e7
    assert len(after) - 1 <= span_periods + 1, (len(after), span_periods, gaps)
    for (t0, _, w0, _), (t1, _, w1, _) in zip(after, after[1:]):
        assert (w1 - w0) / ((t1 - t0) / 1e9) <= AMAX * (1 + 1e-6)
    time.sleep((MAX_CATCH_UP + 15) * 0.01)
    lab.spin_for(0.2)
    assert drive.periods_skipped > MAX_CATCH_UP
