"""Servo-drive command logic, the virtual motor behind it, and the drive track (no ROS).

:class:`DriveController` handles a drive's commands (enable, latched e-stop, refusals,
speed limit, setpoint ramp, watchdog) and hands the setpoint to a *motor backend*;
:class:`VirtualMotor` is the lab's backend, a first-order velocity loop (docs/design.md,
"Servo drive"). :class:`DriveTrack` turns the measured ``/drive/state`` samples into the
drive speed at the rig's and the twin's model sample times, bit-identically for both.

Example
-------
>>> ctl = DriveController(max_speed=31.4, max_acceleration=10.0, time_constant=0.05)
>>> ctl.enable(True)
>>> ctl.command(5.236)
5.236
>>> phi, omega = ctl.step(0.01)
"""
from __future__ import annotations

import math
from numbers import Real
from typing import Protocol

import numpy as np

from drill_twin.errors import CommandRejected


class MotorBackend(Protocol):
    """What :class:`DriveController` needs from a motor (virtual or real)."""

    phi: float
    omega: float

    def step(self, dt: float, ref0: float, ref1: float) -> tuple[float, float]:
        """Follow a speed reference going linearly from ``ref0`` to ``ref1`` over ``dt`` s."""
        ...  # pragma: no cover

    def halt(self) -> None:
        """Stop now: remove power and brake (a real drive: safe torque off + brake)."""
        ...  # pragma: no cover


class VirtualMotor:
    """First-order velocity loop tau * dOmega/dt = ref - Omega, angle phi = integral of Omega.

    Integrated exactly for a reference linear within the step (the controller's ramp), so
    any ``dt`` is stable. With the reference rate limited to ``a_max`` the tracking error
    obeys de/dt = r' - e/tau, so |e| <= a_max*tau and |Omega'| <= a_max.

    Parameters
    ----------
    time_constant : float
        Speed-loop time constant tau, in s (> 0).
    phi, omega : float
        Initial angle (rad) and speed (rad/s).
    """

    def __init__(self, time_constant: float, phi: float = 0.0, omega: float = 0.0):
        self.time_constant = time_constant
        self.phi = float(phi)
        self.omega = float(omega)

    @property
    def time_constant(self) -> float:
        """Speed-loop time constant tau, in s."""
        return self._tau

    @time_constant.setter
    def time_constant(self, tau: float) -> None:
        if not (math.isfinite(tau) and tau > 0.0):
            raise ValueError(f'drive.time_constant = {tau!r} is out of range: must be > 0 s')
        self._tau = float(tau)

    def step(self, dt: float, ref0: float, ref1: float) -> tuple[float, float]:
        """Advance ``dt`` s with the reference linear from ``ref0`` to ``ref1`` (rad/s)."""
        if dt <= 0.0:
            return self.phi, self.omega
        tau = self._tau
        slope = (ref1 - ref0) / dt
        # exact solution: Omega(t) = r(t) - s*tau + (Omega0 - r0 + s*tau) * exp(-t/tau)
        c = self.omega - ref0 + slope * tau
        decay = math.exp(-dt / tau)
        self.phi += (ref0 * dt + 0.5 * slope * dt * dt - slope * tau * dt
                     - c * tau * math.expm1(-dt / tau))
        self.omega = ref1 - slope * tau + c * decay
        return self.phi, self.omega

    def halt(self) -> None:
        """Stop at once (brake engaged / power removed): the speed becomes exactly 0."""
        self.omega = 0.0


def _as_speed(value: object) -> float:
    """A command value as float, or CommandRejected for anything that is not a real number."""
    if isinstance(value, bool) or not isinstance(value, (Real, np.floating, np.integer)):
        raise CommandRejected(
            f'drive command {value!r} refused: expected a number in rad/s, '
            f'got {type(value).__name__}')
    speed = float(value)  # type: ignore[arg-type]
    if not math.isfinite(speed):
        raise CommandRejected(f'drive command {speed!r} refused: not finite')
    return speed


#: below this speed (rad/s), with a zero setpoint, the motor counts as at standstill
STANDSTILL_SPEED = 1e-3


class DriveController:
    """Servo-drive command logic: enable, latched e-stop, limits, ramp, watchdog.

    The controller starts *disabled* with a zero target. While disabled or e-stopped the
    target is zero and the setpoint ramps down to it at ``max_acceleration`` (IEC 60204-1
    stop category 1); a faster e-stop would only wind the shaft up more, the bottom-hole
    assembly stops at the pace of the torsional mode, sqrt(K/J) ~ 19 rad/s.

    Parameters
    ----------
    max_speed : float
        Speed limit, in rad/s; commands with ``|value| > max_speed`` are refused.
    max_acceleration : float
        Ramp limit on the setpoint, in rad/s^2.
    time_constant : float
        Time constant of the :class:`VirtualMotor` speed loop, in s (ignored when
        ``motor`` is given).
    watchdog_timeout : float
        If no command is accepted for this long (s), the target drops to zero;
        0 disables the watchdog. Only *accepted* commands feed it: a stream of refused
        ones (NaN, out of range) does not keep the drive turning. A later accepted
        command starts the drive again (the commander is back).
    motor : MotorBackend, optional
        The motor to drive; a :class:`VirtualMotor` by default.
    """

    def __init__(self, max_speed: float, max_acceleration: float, time_constant: float = 0.05,
                 watchdog_timeout: float = 0.0, motor: MotorBackend | None = None):
        self.motor: MotorBackend = motor if motor is not None else VirtualMotor(time_constant)
        self._target = 0.0
        self.set_limits(max_speed=max_speed, max_acceleration=max_acceleration,
                        watchdog_timeout=watchdog_timeout)
        self._enabled = False
        self._estopped = False
        self._setpoint = self.motor.omega
        self._since_command = 0.0
        self.watchdog_tripped = False
        self.accepted = 0
        self.rejected = 0

    @classmethod
    def from_config(cls, drive, watchdog_timeout: float = 0.0) -> 'DriveController':
        """Build from a :class:`~drill_twin.config.Drive` section."""
        return cls(drive.max_speed, drive.max_acceleration, drive.time_constant,
                   watchdog_timeout)

    @property
    def enabled(self) -> bool:
        """True when the drive is enabled (and not e-stopped)."""
        return self._enabled and not self._estopped

    @property
    def estopped(self) -> bool:
        """True while the e-stop is latched (until :meth:`reset`)."""
        return self._estopped

    @property
    def target(self) -> float:
        """The speed the drive is heading for, in rad/s (0 when disabled or e-stopped)."""
        return self._target if self.enabled else 0.0

    @property
    def setpoint(self) -> float:
        """The ramped speed reference handed to the motor, in rad/s."""
        return self._setpoint

    @property
    def phi(self) -> float:
        """Motor angle, in rad."""
        return self.motor.phi

    @property
    def omega(self) -> float:
        """Motor speed, in rad/s."""
        return self.motor.omega

    @property
    def standstill(self) -> bool:
        """True when the setpoint is 0 and the motor is slower than ``STANDSTILL_SPEED``."""
        return self._setpoint == 0.0 and abs(self.motor.omega) < STANDSTILL_SPEED

    @property
    def max_speed(self) -> float:
        return self._max_speed

    @property
    def max_acceleration(self) -> float:
        return self._max_acc

    @property
    def watchdog_timeout(self) -> float:
        return self._watchdog

    def set_limits(self, *, max_speed: float | None = None,
                   max_acceleration: float | None = None, time_constant: float | None = None,
                   watchdog_timeout: float | None = None) -> None:
        """Change limits at run time (a lowered speed limit also clamps the target)."""
        checks = (('drive.max_speed', max_speed), ('drive.max_acceleration', max_acceleration))
        for key, value in checks:
            if value is not None and not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{key} = {value!r} is out of range: must be > 0')
        if watchdog_timeout is not None and not (math.isfinite(watchdog_timeout)
                                                 and watchdog_timeout >= 0.0):
            raise ValueError(f'watchdog_timeout = {watchdog_timeout!r} is out of range: '
                             'must be >= 0 s (0 disables it)')
        if max_speed is not None:
            self._max_speed = float(max_speed)
            self._target = min(max(self._target, -self._max_speed), self._max_speed)
        if max_acceleration is not None:
            self._max_acc = float(max_acceleration)
        if time_constant is not None:
            self.motor.time_constant = time_constant  # type: ignore[attr-defined]
        if watchdog_timeout is not None:
            self._watchdog = float(watchdog_timeout)

    def enable(self, on: bool) -> None:
        """Enable or disable. Enabling while e-stopped is refused; disabling zeroes the target.

        Raises
        ------
        CommandRejected
            ``on`` is True while the e-stop is latched.
        """
        if on and self._estopped:
            raise CommandRejected('drive enable refused: e-stop is latched (reset it first)')
        if not on or not self._enabled:
            self._target = 0.0  # a fresh enable never resumes an old speed
        self._enabled = bool(on)

    def estop(self) -> None:
        """Latch the e-stop: disable, zero the target, refuse commands until :meth:`reset`."""
        self._estopped = True
        self._enabled = False
        self._target = 0.0

    def reset(self) -> None:
        """Clear the e-stop latch. The drive stays disabled until enabled again."""
        self._estopped = False
        self._enabled = False
        self._target = 0.0

    def command(self, value: object) -> float:
        """Set the target speed (rad/s) and return it; refused commands change nothing.

        Raises
        ------
        CommandRejected
            Non-numeric or non-finite value, ``|value| > max_speed``, drive disabled or
            e-stopped. The message names the value and the reason.
        """
        try:
            speed = _as_speed(value)
            if self._estopped:
                raise CommandRejected(
                    f'drive command {speed:g} rad/s refused: e-stop is latched')
            if not self._enabled:
                raise CommandRejected(
                    f'drive command {speed:g} rad/s refused: drive is disabled')
            if abs(speed) > self._max_speed:
                raise CommandRejected(
                    f'drive command {speed:g} rad/s refused: outside the allowed range '
                    f'[-{self._max_speed:g}, {self._max_speed:g}] rad/s (drive.max_speed)')
        except CommandRejected:
            self.rejected += 1
            raise
        self._target = speed
        self._since_command = 0.0
        self.watchdog_tripped = False
        self.accepted += 1
        return speed

    def halt(self) -> None:
        """Disable and stop the motor at once, without the ramp (the last resort of shutdown).

        For when a controlled stop is not possible (timed out, aborted, control loop failed);
        a real backend removes power (safe torque off) and applies the brake.
        """
        self._enabled = False
        self._target = 0.0
        self._setpoint = 0.0
        self.motor.halt()

    def step(self, dt: float) -> tuple[float, float]:
        """Advance ``dt`` s: watchdog, setpoint ramp, motor. Returns (phi rad, omega rad/s)."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f'dt = {dt!r} is invalid: must be finite and >= 0 s')
        if dt == 0.0:
            return self.motor.phi, self.motor.omega
        self._since_command += dt
        if (self._watchdog > 0.0 and self._target != 0.0
                and self._since_command > self._watchdog):
            self._target = 0.0
            self.watchdog_tripped = True
        goal = self.target
        s0 = self._setpoint
        diff = goal - s0
        t_reach = abs(diff) / self._max_acc
        if t_reach >= dt:
            s1 = s0 + math.copysign(self._max_acc * dt, diff)
            self.motor.step(dt, s0, s1)
        else:  # the ramp ends inside this step: ramp, then hold
            s1 = goal
            self.motor.step(t_reach, s0, goal)
            self.motor.step(dt - t_reach, goal, goal)
        self._setpoint = s1
        return self.motor.phi, self.motor.omega


class DriveTrack:
    """Time-stamped drive samples -> drive speed and angle at model sample times.

    Samples are ``(t_ns, phi, omega)`` from ``/drive/state``. :meth:`offer` drops (and
    names, see ``DROP_REASONS``) non-finite samples, speeds beyond ``max_speed``, duplicate
    or older stamps, and stamps more than ``max_lead_ns`` ahead of the consumer's clock
    (one would make every correct sample after it look out of order). Dropped samples
    leave the track unchanged; gaps are not filled in (the consumer decides when the
    stream is stale). :meth:`omega_at` interpolates linearly and holds the first/last
    value outside; times are taken relative to a sample (exact in float64 below 104 days),
    so pruning does not change the result and two consumers get bit-identical speeds.
    """

    #: why :meth:`offer` drops a sample
    DROP_REASONS = ('nonfinite', 'implausible', 'duplicate', 'out_of_order', 'future')

    def __init__(self) -> None:
        self._t: list[int] = []
        self._phi: list[float] = []
        self._omega: list[float] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def latest_ns(self) -> int | None:
        """Stamp of the newest sample, in ns (None when empty)."""
        return self._t[-1] if self._t else None

    @property
    def latest_omega(self) -> float:
        return self._omega[-1] if self._omega else 0.0

    def add(self, t_ns: int, phi: float, omega: float) -> bool:
        """Append a sample; returns False if it was dropped (see :meth:`offer`)."""
        return self.offer(t_ns, phi, omega) is None

    def offer(self, t_ns: int, phi: float, omega: float, *, now_ns: int | None = None,
              max_lead_ns: int = 0, max_speed: float = math.inf) -> str | None:
        """Append a sample unless the stream policy drops it.

        Parameters
        ----------
        t_ns : int
            Stamp, in ns.
        phi, omega : float
            Drive angle (rad) and speed (rad/s).
        now_ns : int, optional
            The consumer's clock, in ns; with it, stamps later than
            ``now_ns + max_lead_ns`` are dropped as 'future'.
        max_lead_ns : int
            Tolerated lead of a stamp over ``now_ns`` (clock offsets), in ns.
        max_speed : float
            Speeds with ``|omega| > max_speed`` (rad/s) are dropped as 'implausible'.

        Returns
        -------
        str or None
            None if the sample was appended, else its reason from ``DROP_REASONS``.
        """
        if not (math.isfinite(phi) and math.isfinite(omega)):
            return 'nonfinite'
        if abs(omega) > max_speed:
            return 'implausible'
        if self._t and t_ns == self._t[-1]:
            return 'duplicate'
        if self._t and t_ns < self._t[-1]:
            return 'out_of_order'
        if now_ns is not None and t_ns > now_ns + max_lead_ns:
            return 'future'
        self._t.append(int(t_ns))
        self._phi.append(float(phi))
        self._omega.append(float(omega))
        return None

    def _interp(self, t_ns: np.ndarray, values: list[float]) -> np.ndarray:
        t = np.asarray(t_ns, dtype=np.int64)
        if not self._t:
            return np.zeros(t.shape)
        base = self._t[0]
        xp = np.asarray(self._t, dtype=np.int64) - base
        return np.interp((t - base).astype(np.float64), xp.astype(np.float64),
                         np.asarray(values, dtype=np.float64))

    def omega_at(self, t_ns: np.ndarray) -> np.ndarray:
        """Drive speed at each time (ns), in rad/s."""
        return self._interp(t_ns, self._omega)

    def phi_at(self, t_ns: int) -> float:
        """Drive angle at a time (ns), in rad (linear interpolation)."""
        return float(self._interp(np.array([t_ns]), self._phi)[0])

    def prune(self, before_ns: int) -> None:
        """Forget samples no longer needed for times >= ``before_ns`` (keeps one before)."""
        i = int(np.searchsorted(np.asarray(self._t, dtype=np.int64), before_ns, 'right')) - 1
        if i > 0:
            del self._t[:i], self._phi[:i], self._omega[:i]
