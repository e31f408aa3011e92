"""Servo-drive interface node: command checking, enable / e-stop services, drive state.

``ros2 run drill_twin servo_drive [--ros-args -p enabled_on_start:=true]``

Safety behaviour, in one place:

* starts disabled; ``drive/enable`` (or the read-only ``enabled_on_start``) enables it;
* refuses non-finite commands, commands beyond ``drive.max_speed`` and commands while
  disabled or e-stopped (logged with the running count; the state is unchanged); another
  message type on ``drive/command`` never matches (DDS type check); wrong-typed, unset or
  out-of-range parameter updates are refused naming the key, and so is switching
  ``use_sim_time`` while running (:mod:`drill_twin.nodes.parameters`);
* speed and acceleration limits hold whatever it is sent: the setpoint is rate limited,
  the first-order motor cannot accelerate faster than its reference (model/drive.py);
* command watchdog, *on by default* (3 s): the drive ramps to zero when no command has
  been accepted for ``watchdog_timeout`` s (a drive turning on after its commander died
  is the hazard), so commanders re-send their setpoint (the lab's operator at 10 Hz;
  ``ros2 topic pub`` at 1 Hz, which 3 s tolerates with two losses); 0 switches it off;
* the e-stop latches until ``drive/reset``; reset leaves the drive disabled;
* the control loop keeps ``publish_rate`` on a loaded machine: its states are stamped on a
  fixed grid, and a tick that comes late by whole periods steps and publishes the missed
  periods' states first (at most ``MAX_CATCH_UP``); a longer stall is skipped, logged and
  counted (``periods_skipped``);
* commands, enable and reset only from ``allowed_commanders`` (the e-stop from anyone unless
  ``estop_open_to_all`` is false), refusals counted per sender; ``main`` refuses to start
  beside another drive on the domain (:mod:`drill_twin.nodes.access`);
* shutdown (SIGINT, SIGTERM, an exception escaping a callback, see
  :func:`drill_twin.nodes.runtime.run_nodes`) is a controlled stop: disable, ramp to zero
  at ``drive.max_acceleration`` while publishing the state (at most ``stop_timeout`` s, a
  second signal cuts it short), halt, publish a final zero-speed state.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any

from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from drill_twin.config import param_metadata
from drill_twin.model.drive import DriveController
from drill_twin.errors import CommandRejected
from drill_twin.nodes.access import CommandGate, refuse_second_drive
from drill_twin.nodes.messages import TopicWriter, sample_columns
from drill_twin.nodes.qos import COMMAND_QOS, STATE_QOS, reliable
from drill_twin.nodes.runtime import run_nodes
from drill_twin.nodes.parameters import NodeParameters

#: the effort falls back to 0 when the rig's sample bus is older than this
EFFORT_TIMEOUT_NS = 500_000_000
DRIVE_KEYS = ('drive.max_speed', 'drive.max_acceleration', 'drive.time_constant')
#: /drive/state's publisher keeps 2 s of states (as the sample streams, nodes/qos.py): a
#: recorder in another process that a loaded machine stalls for 0.5 s (STATE_QOS's depth
#: at 100 Hz) lost resends in bench/bench_lab.py --sweep
STATE_PUB_QOS = reliable(200)
#: the most missed state periods a late control-loop tick makes up for (0.25 s at 100 Hz);
#: a stall longer than that is skipped (counted in ``periods_skipped``, logged)
MAX_CATCH_UP = 25
#: default command watchdog, s (see the module docstring)
WATCHDOG_DEFAULT = 3.0
DRIVE_EXTRAS = {
    'watchdog_timeout': (WATCHDOG_DEFAULT, param_metadata(
        's', 0.0, 60.0, desc='target -> 0 if no command is accepted for this long '
        '(0: watchdog off)')),
    'stop_timeout': (5.0, param_metadata(
        's', 0.0, 600.0, lo_open=True,
        desc='longest controlled stop at shutdown; then the drive halts')),
    'publish_rate': (100.0, param_metadata(
        'Hz', 1.0, 1000.0, read_only=True,
        desc='/drive/state rate (also the control-loop step rate)')),
    'enabled_on_start': (False, param_metadata('bool', read_only=True,
                                               desc='enable the drive at start-up')),
    'allowed_commanders': (['*'], param_metadata(
        '-', read_only=True, desc='node names obeyed on drive/command, enable and reset '
        '(name, /ns/name; *: every node); see nodes/access.py')),
    'estop_open_to_all': (True, param_metadata(
        'bool', read_only=True, desc='every node may trigger drive/estop')),
}


class ServoDriveNode(Node):
    """The drive: a :class:`~drill_twin.model.drive.DriveController` behind ROS interfaces.

    Safety behaviour: module docstring. Refused commands are logged (throttled to one a
    second, with the running count) and counted in ``rejected``.

    Subscribes
    ----------
    drive/command : std_msgs/Float64
        Target drive speed, rad/s.
    rig/samples : std_msgs/Float64MultiArray
        The rig's sample bus, for the effort (shaft torque) of the virtual motor.

    Publishes
    ---------
    drive/state : sensor_msgs/JointState at ``publish_rate``, stamp = node clock
        ``top_drive``: position = motor angle phi (rad), velocity = speed (rad/s),
        effort = reaction torque K*Theta + C*Theta_dot (N*m) as the rig reports it (the
        ``shaft_torque`` column of the newest /rig/samples block, the same number as
        /rig/truth's ``rotor_twist`` effort, read from the 50 Hz bus instead of the 1 kHz
        stream); 0 while no rig is running (no block for 0.5 s).

    Services
    --------
    drive/enable : std_srvs/SetBool (refused while e-stopped)
    drive/estop : std_srvs/Trigger (latched: disables, ramps to 0, refuses commands)
    drive/reset : std_srvs/Trigger (clears the e-stop; the drive stays disabled)

    Parameters
    ----------
    ``drive.max_speed``, ``drive.max_acceleration``, ``drive.time_constant`` (config keys),
    ``watchdog_timeout`` (s, 0: off), ``stop_timeout`` (s, longest controlled stop at
    shutdown), ``publish_rate`` (Hz, read-only), ``enabled_on_start`` (read-only): units,
    defaults and ranges in each parameter's descriptor.
    """

    def __init__(self, **kwargs: Any):
        super().__init__('servo_drive', **kwargs)
        self.params = NodeParameters(self, sections=('drive',), keys=DRIVE_KEYS,
                                     extras=DRIVE_EXTRAS, on_change=self._on_params,
                                     lock_time_source=True)
        drive = self.params.config().drive
        self.controller = DriveController.from_config(drive, self.params['watchdog_timeout'])
        if self.params['enabled_on_start']:
            self.controller.enable(True)
        self.effort = 0.0
        self._effort_ns = 0
        self._last_ns: int | None = None
        self._watchdog_reported = False
        self._next_ns: int | None = None   # the control loop's next state stamp
        self.periods_caught_up = 0   # states published late for a tick that came late
        self.periods_skipped = 0     # states never published: stalls beyond MAX_CATCH_UP
        self._state = TopicWriter(self, '/drive/state', STATE_PUB_QOS,
                                  ('phi', 'omega', 'effort'))
        self.create_subscription(Float64, 'drive/command', self._on_command, COMMAND_QOS)
        self.create_subscription(Float64MultiArray, 'rig/samples', self._on_samples,
                                 STATE_QOS)
        self.create_service(SetBool, 'drive/enable', self._on_enable)
        self.create_service(Trigger, 'drive/estop', self._on_estop)
        self.create_service(Trigger, 'drive/reset', self._on_reset)
        self._timer = self.create_timer(1.0 / self.params['publish_rate'], self._tick)
        self._closed = False
        self.access = CommandGate(self, self.params['allowed_commanders'])
        watchdog = self.controller.watchdog_timeout
        self.get_logger().info(
            f'servo drive {"enabled" if self.controller.enabled else "disabled"}: '
            f'max {drive.max_speed:g} rad/s, {drive.max_acceleration:g} rad/s^2, '
            f'tau {drive.time_constant:g} s, command watchdog '
            + (f'{watchdog:g} s' if watchdog > 0 else 'OFF'))

    @property
    def rejected(self) -> int:
        """Number of refused commands so far."""
        return self.controller.rejected

    def _on_params(self, changed: dict[str, Any]) -> None:
        v = self.params
        target = self.controller.target
        self.controller.set_limits(max_speed=v['drive.max_speed'],
                                   max_acceleration=v['drive.max_acceleration'],
                                   time_constant=v['drive.time_constant'],
                                   watchdog_timeout=v['watchdog_timeout'])
        self.get_logger().info(f'drive limits updated: {changed}')
        if self.controller.target != target:
            self.get_logger().warning(
                f'target {target:g} rad/s is beyond the new drive.max_speed: now '
                f'{self.controller.target:g} rad/s')
        if 'watchdog_timeout' in changed and v['watchdog_timeout'] == 0.0:
            self.get_logger().warning('command watchdog switched OFF')

    def _on_command(self, msg: Float64) -> None:
        try:
            if self.access.topic_allowed('/drive/command'):
                self.controller.command(msg.data)
        except CommandRejected as exc:
            self.get_logger().warning(f'{exc} ({self.controller.rejected} refused so far)',
                                      throttle_duration_sec=1.0)

    def _on_samples(self, msg: Float64MultiArray) -> None:
        try:
            torque = sample_columns(msg, ('shaft_torque',))
        except ValueError:
            return
        if not torque.size:
            return
        value = float(torque[-1, 0])
        if math.isfinite(value):
            self.effort = value
            self._effort_ns = self.get_clock().now().nanoseconds

    def _on_enable(self, request, response):
        if not self.access.service_allowed('/drive/enable'):
            return self._refused(response)
        try:
            self.controller.enable(request.data)
            response.success = True
            response.message = 'drive enabled' if request.data else 'drive disabled'
            self.get_logger().info(response.message)
        except CommandRejected as exc:
            response.success = False
            response.message = str(exc)
            self.get_logger().warning(response.message)
        return response

    def _refused(self, response):
        response.success = False
        response.message = 'refused: caller not on allowed_commanders'
        return response

    def _on_estop(self, request, response):
        if (not self.params['estop_open_to_all']
                and not self.access.service_allowed('/drive/estop')):
            return self._refused(response)
        self.controller.estop()
        response.success = True
        response.message = 'e-stop latched: ramping to 0, commands refused until reset'
        self.get_logger().error(response.message)
        return response

    def _on_reset(self, request, response):
        if not self.access.service_allowed('/drive/reset'):
            return self._refused(response)
        was = self.controller.estopped
        self.controller.reset()
        response.success = True
        response.message = ('e-stop cleared; drive disabled (enable to run)' if was
                            else 'no e-stop latched; drive disabled')
        self.get_logger().info(response.message)
        return response

    def _tick(self) -> None:
        """One control period: step the drive and publish its state, on a fixed grid.

        The states are stamped on the loop's grid (one ``publish_rate`` period apart, its
        phase the earliest tick seen): a tick late by whole periods (the process did not get
        the CPU in time) steps and publishes the periods it missed first -- up to
        ``MAX_CATCH_UP``; a longer stall is skipped, counted and logged -- and a second
        call within the same period (EventsExecutor's timers make up a late one
        themselves) publishes nothing. No stamp is ahead of the node clock.
        """
        now = self.get_clock().now().nanoseconds
        period_ns = int(1e9 / self.params['publish_rate'])
        due = self._next_ns
        if due is not None and now + period_ns // 2 < due and \
                (self._last_ns is None or now >= self._last_ns):
            return                      # this period's state is out already
        if due is None or (self._last_ns is not None and now < self._last_ns):
            stamps = [now]              # the first tick, or the clock went back (sim time)
        elif now - due > MAX_CATCH_UP * period_ns:
            skipped = (now - due) // period_ns
            self.periods_skipped += skipped
            self.get_logger().warning(
                f'drive loop stalled for {(now - due) / 1e9 + period_ns / 1e9:.3f} s: '
                f'{skipped} state periods skipped ({self.periods_skipped} so far)',
                throttle_duration_sec=1.0)
            stamps = [now]
        else:
            start = min(due, now)       # a tick up to half a period early moves the grid
            stamps = [start + k * period_ns for k in range((now - start) // period_ns + 1)]
            self.periods_caught_up += len(stamps) - 1
        for t in stamps:
            dt = 0.0 if self._last_ns is None else max(0.0, (t - self._last_ns) / 1e9)
            self._last_ns = t
            self._publish(t, *self.controller.step(dt))
        self._next_ns = stamps[-1] + period_ns
        if self.controller.watchdog_tripped and not self._watchdog_reported:
            self.get_logger().warning(
                f'no command for {self.controller.watchdog_timeout:g} s: watchdog -> 0 rad/s')
        self._watchdog_reported = self.controller.watchdog_tripped

    def _publish(self, t_ns: int, phi: float, omega: float) -> None:
        """Publish the drive state; the effort is 0 once the rig's bus is stale."""
        fresh = t_ns - self._effort_ns < EFFORT_TIMEOUT_NS
        self._state.publish_one(t_ns, (phi, omega, self.effort if fresh else 0.0))

    def _stamp_after_last(self, min_step_ns: int = 1) -> int:
        """Node-clock time, but never before the last published stamp + ``min_step_ns``."""
        now = self.get_clock().now().nanoseconds
        if self._last_ns is not None and now < self._last_ns + min_step_ns:
            now = self._last_ns + min_step_ns
        return now

    def controlled_stop(self, timeout: float | None = None,
                        abort: threading.Event | None = None) -> bool:
        """Disable and ramp to rest, publishing the state; returns True at standstill.

        Runs its own loop at ``publish_rate`` (no executor needed, so it also works after
        an exception broke the spin). The deceleration is ``drive.max_acceleration``, as
        for disable and e-stop. Gives up after ``timeout`` s (default ``stop_timeout``),
        when ``abort`` is set or when the control step itself fails; :meth:`close` then
        halts the motor.
        """
        if self._closed:
            return self.controller.standstill
        self._timer.cancel()
        self.controller.enable(False)
        if self.controller.standstill:
            return True
        limit = self.params['stop_timeout'] if timeout is None else timeout
        period = 1.0 / self.params['publish_rate']
        period_ns = int(period * 1e9)
        self.get_logger().warning(
            f'controlled stop from {self.controller.omega:g} rad/s at '
            f'{self.controller.max_acceleration:g} rad/s^2')
        deadline = time.monotonic() + limit
        try:
            while not self.controller.standstill:
                if time.monotonic() > deadline or (abort is not None and abort.is_set()):
                    self.get_logger().error('controlled stop cut short: halting the drive')
                    return False
                time.sleep(period)
                # stamps advance by at least one period even if the node clock does not
                # (use_sim_time without /clock): the stop must not wait for a simulation
                now = self._stamp_after_last(period_ns)
                dt = 0.0 if self._last_ns is None else (now - self._last_ns) / 1e9
                self._last_ns = now
                self._publish(now, *self.controller.step(dt))
        except Exception as exc:  # noqa: BLE001 - the stop must end in close()'s halt
            self.get_logger().error(f'controlled stop failed ({exc!r}): halting the drive')
            return False
        return True

    def wait_state_delivered(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s until every reliable subscriber (a recorder in another
        process) acknowledged the published states; True if all did."""
        try:
            return bool(self._state.publisher.wait_for_all_acked(Duration(seconds=timeout)))
        except Exception:  # noqa: BLE001 - best effort during shutdown
            return False

    def close(self) -> None:
        """Shutdown: disable, halt the motor if it still turns, publish zero (idempotent).

        Call :meth:`controlled_stop` first for a ramped stop; without it the motor is
        halted at once (the last resort: a real drive would remove power and brake).
        """
        if self._closed:
            return
        self._closed = True
        self._timer.cancel()
        self.controller.enable(False)
        if not self.controller.standstill:
            self.get_logger().warning(
                f'drive halted at {self.controller.omega:g} rad/s without a ramp')
        self.controller.halt()
        # one state period after the last one, as the ramp's states were (the stamp comes
        # from the clock after the wait, never ahead of it)
        period_ns = int(1e9 / self.params['publish_rate'])
        if self._last_ns is not None:
            wait_ns = self._last_ns + period_ns - self.get_clock().now().nanoseconds
            if 0 < wait_ns <= period_ns:
                time.sleep(wait_ns / 1e9)
        self._state.publish_one(self._stamp_after_last(), (self.controller.phi, 0.0, 0.0))
        # the context is shut down right after close(): wait (bounded) until every
        # reliable subscriber has the zero state (bench/fault_injection.py saw it lost)
        try:
            self._state.publisher.wait_for_all_acked(Duration(seconds=0.5))
        except Exception:  # noqa: BLE001 - best effort during shutdown
            pass
        self.get_logger().info('servo drive shut down: disabled, zero speed published')


def main(args: list[str] | None = None) -> int:
    """``servo_drive`` executable."""
    def checked_drive() -> ServoDriveNode:
        claim = refuse_second_drive()  # two drives on one domain: exit 2; look first
        drive = ServoDriveNode()
        claim.destroy_node()
        return drive

    return run_nodes([checked_drive], args, prog='servo_drive')


if __name__ == '__main__':
    raise SystemExit(main())
