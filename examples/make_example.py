"""Make the example DAQ files from a simulation, in the units a lab DAQ would log.

    python examples/make_example.py        # writes examples/daq_50rpm.csv and .mat

The columns: t (s), ax, ay (g), dx, dy (mm, rotor-centre displacement from a proximity
probe pair), torque (N*mm, strain gauge), speed (rpm, drive encoder). 8 s at 250 Hz after
a 60 s run-up, so the files stay small.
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


if __name__ == '__main__':
    main()
