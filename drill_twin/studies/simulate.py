"""Offline simulation of the virtual rig, written as contract messages (no ROS needed).

:func:`run_simulation` hands every message (a dict with the ROS 2 field names, encoded as a
live node's) to a sink such as :class:`~drill_twin.recording.writer.McapRecorder`: the
DAQ topics and model forces at the DAQ rate, ``/drive/state`` at ``drive_rate``,
``/drive/command`` whenever the profile commands a new speed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np

from drill_twin.config import Config
from drill_twin.errors import ConfigError
from drill_twin.contract import TOPICS, accel_covariance
from drill_twin.contract.messages import encoder, model_block, model_columns
from drill_twin.contract.stamps import seconds_to_ns
from drill_twin.contract.units import NS_PER_S
from drill_twin.model.rotor import Model, Outputs
from drill_twin.model.profile import SpeedProfile
from drill_twin.model.sensors import Accelerometer, StrainGauge

SIM_TOPICS = ('/drive/command', '/drive/state', '/rig/accel', '/rig/torque', '/rig/truth',
              '/twin/mud_force', '/twin/contact_force')


class Sink(Protocol):
    def add_channel(self, topic: str, type_name: str, qos: Any = None) -> int: ...

    def write(self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int) -> None: ...


@dataclass
class SimulationResult:
    """What a run produced: message counts per topic and the model's final state."""

    counts: dict[str, int]
    duration_s: float
    final_state: np.ndarray
    samples: int
    radius_m: np.ndarray        # rotor-centre radius at every sample, m
    in_contact: np.ndarray      # stator contact flag at every sample

    def describe(self, clearance: float) -> str:
        """One line on the rotor over the second half of the run."""
        half = slice(len(self.radius_m) // 2, None)
        r = self.radius_m[half]
        if r.size == 0:
            return 'rotor: no samples'
        return (f'rotor (second half): mean radius {r.mean() * 1e3:.2f} mm, '
                f'max {r.max() * 1e3:.2f} mm (clearance {clearance * 1e3:.1f} mm), '
                f'in contact {100 * self.in_contact[half].mean():.0f} % of the time')


def check_profile(cfg: Config, profile: SpeedProfile) -> None:
    """Refuse a profile the servo would refuse (|speed| above ``drive.max_speed``)."""
    if profile.max_abs > cfg.drive.max_speed:
        raise ConfigError(f'speed profile reaches {profile.max_abs:g} rad/s, above '
                          f'drive.max_speed = {cfg.drive.max_speed:g} rad/s')


def run_simulation(cfg: Config, duration: float, sink: Sink, *,
                   profile: SpeedProfile | None = None, start_ns: int = 0,
                   drive_rate: float = 100.0, block_s: float = 1.0,
                   start_at_speed: bool = False, qos: Any = None,
                   progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Simulate ``duration`` s and write every contract topic to ``sink``.

    Parameters
    ----------
    cfg : Config
        Model and sensor parameters (``sensors.rate``: DAQ rate, Hz; ``sensors.seed``).
    duration : float
        Model time to simulate, in s.
    profile : SpeedProfile, optional
        Commanded drive speed; default constant ``cfg.drive.speed``.
    start_ns, drive_rate : int, float
        Stamp of t = 0, ns since the epoch; /drive/state rate, Hz (divides the DAQ rate).
    start_at_speed : bool
        Start with drive and rotor already spinning at the first command (no run-up).
    progress : callable, optional
        Called with the model seconds done after every block.
    """
    profile = profile or SpeedProfile.constant(cfg.drive.speed)
    check_profile(cfg, profile)
    fs = cfg.sensors.rate
    n_total = int(round(duration * fs))
    drive_every = fs / drive_rate
    if drive_every < 1 or abs(drive_every - round(drive_every)) > 1e-9:
        raise ConfigError(f'drive rate {drive_rate:g} Hz must divide the DAQ rate '
                          f'sensors.rate = {fs:g} Hz')
    drive_every = int(round(drive_every))
    omega0 = float(profile.at(0.0)) if start_at_speed else 0.0
    model = Model(cfg, sample_rate=fs, omega0=omega0)
    accel, gauge = Accelerometer(cfg.sensors), StrainGauge(cfg.sensors)
    frame = cfg.sensors.accel_frame
    for topic in SIM_TOPICS:
        sink.add_channel(topic, TOPICS[topic], qos)
    counts = {t: 0 for t in SIM_TOPICS}

    def put(topic: str, msg: dict, t_ns: int) -> None:
        sink.write(topic, msg, t_ns, t_ns)
        counts[topic] += 1

    cmd_times = list(profile.command_times(duration))
    command = encoder('/drive/command', ('command',))
    block = max(1, int(round(block_s * fs)))
    done = 0
    radius = np.empty(n_total)
    contact = np.empty(n_total, dtype=bool)
    while done < n_total:
        n = min(block, n_total - done)
        t_s = (done + 1 + np.arange(n)) / fs
        cmd = profile.at(t_s - 1.0 / fs)  # the command in force during each sample
        out = model.advance(n, cmd)
        a = accel.sample(out)
        tq = gauge.sample(out)
        t_ns = start_ns + out.t_ns
        block_end_s = (done + n) / fs
        while cmd_times and cmd_times[0] < block_end_s:
            tc = cmd_times.pop(0)
            t_cmd = start_ns + seconds_to_ns(tc)
            put('/drive/command', command(t_cmd, (float(profile.at(tc)),)), t_cmd)
        _emit_block(put, out, a, tq, t_ns, frame, accel.variance, done, drive_every)
        radius[done:done + n] = np.hypot(out.x, out.y)
        contact[done:done + n] = out.normal_force > 0
        done += n
        if progress:
            progress(done / fs)
    return SimulationResult(counts, n_total / fs, model.state.copy(), n_total, radius, contact)


def _emit_block(put, out: Outputs, a: np.ndarray, tq: np.ndarray, t_ns: np.ndarray,
                frame: str, variance: float, offset: int, drive_every: int) -> None:
    """Write one block, the topics interleaved sample by sample (the file's order)."""
    model = ('/rig/truth', '/twin/mud_force', '/twin/contact_force')
    streams = [('/rig/accel', encoder('/rig/accel', ('ax', 'ay'), frame,
                                      linear_acceleration_covariance=list(
                                          accel_covariance(variance))), a),
               ('/rig/torque', encoder('/rig/torque', ('tz',)), tq[:, None])]
    streams += [(t, encoder(t, model_columns(t)), model_block(t, out)) for t in model]
    streams = [(t, enc, block.tolist()) for t, enc, block in streams]
    drive = encoder('/drive/state', model_columns('/drive/state'))
    drive_rows = model_block('/drive/state', out).tolist()
    for i, ts in enumerate(t_ns.tolist()):
        if (offset + i + 1) % drive_every == 0:
            put('/drive/state', drive(ts, drive_rows[i]), ts)
        for topic, enc, rows in streams:
            put(topic, enc(ts, rows[i]), ts)


def default_start_ns() -> int:
    """Fixed start stamp for reproducible files: 2018-12-28T00:00:00Z (the paper's date)."""
    return 1545955200 * NS_PER_S
