"""Servo-drive logic (core/drive.py) and the prescribed-drive mode of the model; no ROS."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drill_twin.config import Config
from drill_twin.model.drive import DriveController, DriveTrack, VirtualMotor
from drill_twin.errors import CommandRejected
from drill_twin.model.rotor import Model

VMAX, AMAX, TAU = 31.416, 10.0, 0.05


def enabled() -> DriveController:
    ctl = DriveController(VMAX, AMAX, TAU)
    ctl.enable(True)
    return ctl


def run(ctl: DriveController, seconds: float, dt: float = 0.01) -> np.ndarray:
    """(t, phi, omega) rows every dt."""
    rows = []
    for i in range(int(round(seconds / dt))):
        phi, omega = ctl.step(dt)
        rows.append(((i + 1) * dt, phi, omega))
    return np.array(rows)


# -- virtual motor ----------------------------------------------------------------------
def test_virtual_motor_step_response_is_the_exact_first_order_solution():
    m = VirtualMotor(TAU)
    t = 0.0
    for _ in range(30):
        m.step(0.01, 2.0, 2.0)
        t += 0.01
        assert m.omega == pytest.approx(2.0 * (1 - math.exp(-t / TAU)), rel=1e-12)
    # phi is the integral of omega: 2 t - 2 tau (1 - e^{-t/tau})
    assert m.phi == pytest.approx(2.0 * t - 2.0 * TAU * (1 - math.exp(-t / TAU)), rel=1e-12)


def test_virtual_motor_is_stable_for_steps_much_longer_than_tau():
    m = VirtualMotor(1e-4)
    m.step(1.0, 0.0, 3.0)
    assert m.omega == pytest.approx(3.0 - 3.0 * 1e-4, rel=1e-9)  # ramp lag s*tau
    m.step(1.0, 3.0, 3.0)
    assert m.omega == pytest.approx(3.0, abs=1e-12)


# -- controller -------------------------------------------------------------------------
def test_starts_disabled_and_refuses_commands_until_enabled():
    ctl = DriveController(VMAX, AMAX, TAU)
    assert not ctl.enabled
    with pytest.raises(CommandRejected, match='disabled'):
        ctl.command(5.0)
    assert ctl.target == 0.0 and ctl.rejected == 1
    run(ctl, 0.5)
    assert ctl.omega == 0.0 and ctl.phi == 0.0


def test_ramp_respects_the_acceleration_limit_and_settles_on_target():
    ctl = enabled()
    ctl.command(10.472)
    rows = run(ctl, 2.0, dt=0.001)
    acc = np.diff(rows[:, 2]) / 0.001
    assert acc.max() <= AMAX * (1 + 1e-9)
    assert acc.min() >= -1e-9                      # monotonic run-up, no overshoot
    # the ramp ends at 10.472/AMAX = 1.047 s with the loop lagging by AMAX*tau = 0.5 rad/s;
    # that lag then decays as exp(-t/tau): within 1e-3 after tau*ln(0.5/1e-3) = 0.31 s
    i_reach = np.argmax(rows[:, 2] > 10.472 - 1e-3)
    expected = 10.472 / AMAX + TAU * math.log(AMAX * TAU / 1e-3)
    assert rows[i_reach, 0] == pytest.approx(expected, abs=0.005)
    assert rows[-1, 2] == pytest.approx(10.472, abs=1e-6)
    # phi integrates omega (trapezoid of the fine samples)
    phi_trap = np.trapezoid(np.r_[0.0, rows[:, 2]], dx=0.001)
    assert rows[-1, 1] == pytest.approx(phi_trap, rel=1e-5)


def test_step_size_does_not_change_the_motion():
    a, b = enabled(), enabled()
    a.command(8.0)
    b.command(8.0)
    ra = run(a, 1.5, dt=0.0005)
    rb = run(b, 1.5, dt=0.0137)                   # coarse, irregular w.r.t. the ramp end
    assert rb[-1, 2] == pytest.approx(np.interp(rb[-1, 0], ra[:, 0], ra[:, 2]), abs=1e-9)
    assert rb[-1, 1] == pytest.approx(np.interp(rb[-1, 0], ra[:, 0], ra[:, 1]), abs=1e-9)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf, 31.5, -40.0, 'fast', None,
                                 True, [1.0]])
def test_bad_commands_are_refused_and_change_nothing(bad):
    ctl = enabled()
    ctl.command(3.0)
    run(ctl, 0.2)
    before = (ctl.target, ctl.setpoint, ctl.omega, ctl.phi)
    with pytest.raises(CommandRejected) as info:
        ctl.command(bad)
    assert 'refused' in str(info.value)
    assert (ctl.target, ctl.setpoint, ctl.omega, ctl.phi) == before
    assert ctl.rejected == 1 and ctl.accepted == 1


def test_out_of_range_message_names_value_and_range():
    ctl = enabled()
    with pytest.raises(CommandRejected, match=r'40 rad/s .*\[-31.416, 31.416\] rad/s'):
        ctl.command(40.0)


def test_numpy_numbers_and_limit_values_are_accepted():
    ctl = enabled()
    assert ctl.command(np.float64(VMAX)) == VMAX
    assert ctl.command(np.int64(-3)) == -3.0


def test_estop_latches_until_reset_and_ramps_down_at_max_deceleration():
    ctl = enabled()
    ctl.command(10.0)
    run(ctl, 1.5)
    assert ctl.omega == pytest.approx(10.0, abs=1e-3)
    ctl.estop()
    assert ctl.estopped and not ctl.enabled and ctl.target == 0.0
    rows = run(ctl, 2.0, dt=0.001)
    assert (np.diff(rows[:, 2]) / 0.001).min() >= -AMAX * (1 + 1e-9)
    assert rows[-1, 2] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(CommandRejected, match='e-stop'):
        ctl.command(1.0)
    with pytest.raises(CommandRejected, match='e-stop'):
        ctl.enable(True)
    assert ctl.estopped
    ctl.reset()
    assert not ctl.estopped and not ctl.enabled   # reset does not re-enable
    ctl.enable(True)
    assert ctl.command(1.0) == 1.0


def test_disable_stops_and_reenable_does_not_resume_the_old_speed():
    ctl = enabled()
    ctl.command(6.0)
    run(ctl, 1.0)
    ctl.enable(False)
    run(ctl, 1.5)
    assert ctl.omega == pytest.approx(0.0, abs=1e-6)
    ctl.enable(True)
    assert ctl.target == 0.0
    run(ctl, 0.5)
    assert ctl.omega == pytest.approx(0.0, abs=1e-6)


def test_watchdog_zeroes_the_target_without_commands():
    ctl = DriveController(VMAX, AMAX, TAU, watchdog_timeout=0.3)
    ctl.enable(True)
    ctl.command(2.0)
    run(ctl, 0.25)
    assert ctl.target == 2.0 and not ctl.watchdog_tripped
    ctl.command(2.0)                               # a fresh command re-arms it
    run(ctl, 0.25)
    assert ctl.target == 2.0
    run(ctl, 0.1)
    assert ctl.watchdog_tripped and ctl.target == 0.0
    run(ctl, 1.0)
    assert ctl.omega == pytest.approx(0.0, abs=1e-6)


def test_watchdog_off_by_zero():
    ctl = enabled()
    ctl.command(2.0)
    run(ctl, 10.0, dt=0.1)
    assert ctl.target == 2.0 and not ctl.watchdog_tripped


def test_lowering_the_speed_limit_clamps_the_target():
    ctl = enabled()
    ctl.command(20.0)
    ctl.set_limits(max_speed=5.0)
    assert ctl.target == 5.0
    with pytest.raises(ValueError, match='drive.max_acceleration'):
        ctl.set_limits(max_acceleration=0.0)


def test_from_config_uses_the_drive_section():
    ctl = DriveController.from_config(Config().drive)
    assert ctl.max_speed == Config().drive.max_speed
    assert ctl.motor.time_constant == Config().drive.time_constant


# -- drive track ------------------------------------------------------------------------
def test_track_interpolates_holds_and_drops_stale_samples():
    tr = DriveTrack()
    assert tr.add(1_000_000_000, 0.0, 1.0)
    assert tr.add(1_010_000_000, 0.1, 2.0)
    assert not tr.add(1_010_000_000, 0.2, 3.0)       # duplicate stamp
    assert not tr.add(1_005_000_000, 0.2, 3.0)       # out of order
    assert not tr.add(1_020_000_000, math.nan, 3.0)
    w = tr.omega_at(np.array([999_000_000, 1_005_000_000, 1_030_000_000]))
    assert w.tolist() == [1.0, 1.5, 2.0]
    assert tr.phi_at(1_005_000_000) == pytest.approx(0.05)


def test_track_result_does_not_depend_on_pruning():
    """Rig and twin prune at different times; their interpolated speeds must agree."""
    t0 = 1_800_000_000_000_000_000
    a, b = DriveTrack(), DriveTrack()
    rng = np.random.default_rng(1)
    for i in range(50):
        t = t0 + i * 10_000_000 + int(rng.integers(0, 3_000_000))
        w = float(rng.normal())
        a.add(t, 0.0, w)
        b.add(t, 0.0, w)
    query = t0 + 400_000_000 + np.arange(50) * 1_000_000
    b.prune(int(query[0]))
    assert len(b) < len(a)
    assert np.array_equal(a.omega_at(query), b.omega_at(query))


# -- prescribed drive in the model ------------------------------------------------------
def test_prescribed_constant_speed_equals_servo_mode_at_speed():
    """At constant speed the servo ODE has zero derivative; both modes must agree."""
    cfg = Config()
    w = 10.472
    servo = Model(cfg, 1000.0, omega0=w)
    presc = Model(cfg, 1000.0, omega0=w, prescribed=True)
    a = servo.advance(3000, w)
    b = presc.advance(3000, w)
    for name in ('x', 'y', 'beta', 'xdot', 'ydot', 'phi', 'omega_d', 'mud_fx', 'normal_force',
                 'shaft_torque'):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-15), name


def test_prescribed_mode_follows_the_given_speed_exactly():
    cfg = Config()
    m = Model(cfg, 1000.0, prescribed=True)
    t = np.arange(1, 2001) / 1000.0
    omega = np.minimum(10.0 * t, 8.0)               # a ramp to 8 rad/s, then hold
    out = m.advance(2000, omega)
    assert np.array_equal(out.omega_d, omega)      # taken, not tracked through tau
    # phi integrates the piecewise-linear speed exactly (RK4 is exact for a quadratic)
    phi = np.where(t <= 0.8, 5.0 * t ** 2, 3.2 + 8.0 * (t - 0.8))
    assert np.allclose(out.phi, phi, rtol=0, atol=1e-10)
    # the servo mode with the same command lags by the time constant instead
    servo = Model(cfg, 1000.0).advance(2000, omega)
    assert abs(servo.omega_d[500] - omega[500]) > 0.1


def test_prescribed_mode_ignores_the_servo_limits():
    cfg = Config().replace(**{'drive.max_acceleration': 0.001})
    out = Model(cfg, 1000.0, prescribed=True).advance(100, 5.0)
    assert out.omega_d[-1] == 5.0
