"""Make the example DAQ files from simulations, in the units a lab DAQ would log.

    python examples/make_example.py        # writes examples/daq_50rpm.* and daq_torsion.*

daq_50rpm.csv / .mat (lateral rig): t (s), ax, ay (g), dx, dy (mm, rotor-centre
displacement from a proximity probe pair), torque (N*mm, strain gauge), speed (rpm, drive
encoder). 8 s at 250 Hz after a 60 s run-up, so the files stay small.

daq_torsion.mat (torsional rig, saved as MATLAB v5 vectors): time (s), top_speed and
bit_speed (rpm, encoders), bit_torque (N*m), wob (weight on bit, N), plus the scalar fs
(Hz); 20 s at 1 kHz of stick-slip, quantised like a 16-bit DAQ. daq_torsion.csv: the first
4 s at 250 Hz with a names row and a units row, as LabVIEW-style DAQ software writes it.
"""
from pathlib import Path

import numpy as np
from scipy.io import savemat

from drill_twin.config import Config
from drill_twin.model.rotor import Model
from drill_twin.model.sensors import Accelerometer, StrainGauge

G = 9.80665
HERE = Path(__file__).resolve().parent


def main() -> None:
    cfg = Config().replace(**{'sensors.seed': 11})
    rate = 250.0
    model = Model(cfg, sample_rate=rate)
    model.advance(int(60 * rate), cfg.drive.speed)
    out = model.advance(int(8 * rate), cfg.drive.speed)
    acc = Accelerometer(cfg.sensors).sample(out)
    tq = StrainGauge(cfg.sensors).sample(out)
    t = (out.t_ns - out.t_ns[0]) * 1e-9
    cols = {'t': t, 'ax': acc[:, 0] / G, 'ay': acc[:, 1] / G, 'dx': out.x * 1e3,
            'dy': out.y * 1e3, 'torque': tq * 1e3, 'speed': out.omega_d * 30 / np.pi}
    names = list(cols)
    data = np.column_stack([cols[n] for n in names])
    np.savetxt(HERE / 'daq_50rpm.csv', data, delimiter=',', header=','.join(names),
               comments='', fmt='%.9g')
    savemat(HERE / 'daq_50rpm.mat', cols, format='5', do_compression=True)
    print(f'wrote {HERE / "daq_50rpm.csv"} and .mat: {len(t)} samples')


def stick_slip(duration: float = 20.0, rate: float = 1000.0) -> np.ndarray:
    """Rows (t s, top speed rad/s, bit speed rad/s, bit torque N*m, weight on bit N).

    Two-inertia torsional rig: a speed-controlled top drive (60 rpm, droop 0.02 rad/s per
    N*m), a string of stiffness 8 N*m/rad, a bit of 0.03 kg*m^2 with Stribeck friction
    (static 0.45, kinetic 0.25, 1 rad/s) at 10 mm radius under a slowly varying load.
    """
    dt, k, c, inertia, radius = 1e-4, 8.0, 0.05, 0.03, 0.01
    every = int(round(1 / (rate * dt)))
    twist = bit = 0.0
    rows = []
    for i in range(int(duration / dt)):
        t = i * dt
        top = 2 * np.pi - 0.02 * k * twist
        torque = k * twist + c * (top - bit)
        load = 1200.0 * (1 + 0.05 * np.sin(2 * np.pi * 0.3 * t))
        if abs(bit) < 1e-3 and abs(torque) <= 0.45 * load * radius:
            bit = 0.0                          # stuck
        else:
            mu = 0.25 + 0.2 * np.exp(-abs(bit))
            bit += dt * (torque - mu * load * radius * np.sign(bit or torque)) / inertia
        twist += dt * (top - bit)
        if i % every == 0:
            rows.append((t, top, bit, torque, load))
    return np.array(rows)


def torsion() -> None:
    rng = np.random.default_rng(5)
    rows = stick_slip()
    steps = {'top_speed': 0.05, 'bit_speed': 0.05, 'bit_torque': 0.002, 'wob': 0.5}
    rpm = 30 / np.pi
    raw = {'top_speed': rows[:, 1] * rpm, 'bit_speed': rows[:, 2] * rpm,
           'bit_torque': rows[:, 3], 'wob': rows[:, 4]}
    cols = {'time': np.round(rows[:, 0], 6)}
    for name, step in steps.items():     # sensor noise, then the ADC step
        noisy = raw[name] + rng.normal(0.0, 2 * step, rows.shape[0])
        cols[name] = np.round(noisy / step) * step
    savemat(HERE / 'daq_torsion.mat', {**cols, 'fs': 1000.0}, format='5',
            do_compression=True)
    names = ['Time', 'Top speed', 'Bit speed', 'Bit torque', 'WOB']
    units = ['s', 'rpm', 'rpm', 'N*m', 'N']
    part = np.column_stack(list(cols.values()))[:4000:4]
    np.savetxt(HERE / 'daq_torsion.csv', part, delimiter=',', comments='', fmt='%.6g',
               header=','.join(names) + '\n' + ','.join(units))
    print(f'wrote {HERE / "daq_torsion.mat"} ({rows.shape[0]} samples) and .csv '
          f'({part.shape[0]} rows)')


if __name__ == '__main__':
    main()
    torsion()
