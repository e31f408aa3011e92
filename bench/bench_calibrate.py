"""Calibration accuracy and interval coverage over noise seeds (instrument topics only).

Records the instrument topics only (/rig/accel, /rig/torque, /drive/state: no truth, no
twin) of a rig whose parameters differ from the prior, runs ``calibrate`` and prints each
estimate, its error against the truth, its 95 % interval and whether it covers the truth,
per noise seed; then per key: the coverage of the Newey-West (sandwich) intervals that
``calibrate`` reports and, from the same fits, of the white-residual intervals
s^2 (J^T J)^-1 it used before, the mean |error| / sigma of both, and the median width
ratio sandwich / white. Cases: a dry run-up through the resonance (e, k_l, c_l), a ramp
across the mud whirl threshold (D, lambda), and the dry run-up read through an
anti-aliased DAQ (``aa``: the accelerometer's noise low-pass filtered, first order,
``--aa-rho`` per sample: correlated residuals, where the white intervals are too narrow).
Run: ``python bench/bench_calibrate.py [--seeds N] [--cases dry,whirl,aa] [--rate HZ]``.
Targets: e, k_l, c_l within 3 % (90 s run-up 10 -> 60 rpm, dry), D and lambda within 5 %
(90 s ramp 10 -> 100 rpm, mud); intervals covering the truth at their nominal 95 %.
"""
from __future__ import annotations

import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from common import arg_parser, load_average
from drill_twin.config import Config
from drill_twin.model.profile import SpeedProfile
from drill_twin.recording.dataset import load_recording
from drill_twin.recording.writer import McapRecorder
from drill_twin.studies.calibrate import Z95, calibrate
from drill_twin.studies.simulate import run_simulation

INSTRUMENTS = ('/rig/accel', '/rig/torque', '/drive/state')
DRY = ({'mud.enabled': False, 'unbalance.radius': 0.011, 'shaft.lateral_stiffness': 9.9,
        'shaft.lateral_damping': 0.12},
       {'mud.enabled': False, 'unbalance.radius': 0.01}, (10.0, 60.0), 0.03,
       ('unbalance.radius', 'shaft.lateral_stiffness', 'shaft.lateral_damping'))
#: name: (truth, prior, ramp rpm, accuracy target, fitted keys)
CASES = {
    'dry': DRY,
    'whirl': ({'unbalance.radius': 0.02, 'mud.damping': 0.08, 'mud.velocity_ratio': 0.45},
              {'unbalance.radius': 0.02}, (10.0, 100.0), 0.05,
              ('mud.damping', 'mud.velocity_ratio')),
    'aa': DRY,
}
TITLE = {'dry': 'dry run-up', 'whirl': 'whirl crossing',
         'aa': 'dry run-up, anti-aliased DAQ (coloured accelerometer noise)'}


class _Instruments:
    """Sink keeping the instrument topics only; with ``rho`` the accelerometer's readings
    get first-order low-pass noise of std ``std`` (a DAQ's anti-aliasing filter)."""

    def __init__(self, rec: McapRecorder, rho: float = 0.0, std: float = 0.0,
                 seed: int = 0):
        self.rec, self.rho, self.std = rec, rho, std
        self.rng = np.random.default_rng(1000 + seed)
        self.state = np.zeros(2)

    def add_channel(self, topic, type_name, qos=None):
        return self.rec.add_channel(topic, type_name, qos) if topic in INSTRUMENTS else -1

    def write(self, topic, msg, log_ns, pub_ns):
        if topic not in INSTRUMENTS:
            return
        if topic == '/rig/accel' and self.std > 0:
            drive = self.rng.normal(0.0, self.std * math.sqrt(1 - self.rho ** 2), 2)
            self.state = self.rho * self.state + drive
            acc = msg['linear_acceleration']
            acc['x'] += float(self.state[0])
            acc['y'] += float(self.state[1])
        self.rec.write(topic, msg, log_ns, pub_ns)


def run_case(case: str, seeds: range, duration: float, rate: float, aa_rho: float,
             tmp: Path) -> None:
    truth, prior, ramp, target, keys = CASES[case]
    print(f'\n{TITLE[case]} {ramp[0]:g} -> {ramp[1]:g} rpm in {duration:g} s at {rate:g} Hz: '
          f'fit {", ".join(keys)} (target {100 * target:g} %)', flush=True)
    print(f'{"seed":>4} {"key":<26} {"truth":>9} {"estimate":>10} {"err %":>8} '
          f'{"95 % interval":>24} {"covers":>6} {"z":>6} {"z white":>8} {"lag":>4} '
          f'{"fit s":>6}', flush=True)
    rows = {k: [] for k in keys}
    times, lags = [], []
    extra = {'sensors.rate': rate}
    if case == 'aa':
        extra['sensors.accel_noise'] = 0.0        # the DAQ's filtered noise instead
    for seed in seeds:
        path = tmp / f'{case}{seed}.mcap'
        cfg = Config().replace(**{**truth, **extra, 'sensors.seed': seed})
        with McapRecorder(str(path), flush_interval_s=None) as rec:
            sink = (_Instruments(rec, aa_rho, 0.02, seed) if case == 'aa'
                    else _Instruments(rec))
            run_simulation(cfg, duration, sink,
                           profile=SpeedProfile.ramp_rpm(*ramp, duration))
        data = load_recording(path, topics=INSTRUMENTS)
        t0 = time.perf_counter()
        result = calibrate(data, Config().replace(**{**prior, 'sensors.rate': rate}), keys)
        times.append(time.perf_counter() - t0)
        lags.append(result.bartlett_lag)
        for e in result.estimates:
            err = e.value - truth[e.key]
            lo, hi = e.interval
            z, zw = err / e.std, err / e.std_white
            rows[e.key].append((abs(100 * err / truth[e.key]), abs(z), abs(zw),
                                e.std / e.std_white, e.determined))
            print(f'{seed:>4} {e.key:<26} {truth[e.key]:>9.5g} {e.value:>10.6g} '
                  f'{100 * err / truth[e.key]:>+8.4f} {f"[{lo:.6g}, {hi:.6g}]":>24} '
                  f'{str(lo <= truth[e.key] <= hi):>6} {z:>+6.2f} {zw:>+8.2f} '
                  f'{result.bartlett_lag:>4} {times[-1]:>6.1f}', flush=True)
    print(f'{"key":<26} {"max|err| %":>10} {"covers":>7} {"covers white":>12} '
          f'{"mean|z|":>8} {"mean|z| white":>13} {"width/white":>11} {"determined":>10}')
    for key, r in rows.items():
        err, z, zw, ratio, det = (np.array(c) for c in zip(*r))
        # the log-space interval covers the truth iff |log(est / truth)| <= 1.96 sigma_rel,
        # which for these small errors is |z| <= 1.96 to a few 1e-4
        print(f'{key:<26} {err.max():>10.4f} {int(np.sum(z <= Z95)):>4}/{len(z):<2} '
              f'{int(np.sum(zw <= Z95)):>9}/{len(z):<2} {z.mean():>8.2f} {zw.mean():>13.2f} '
              f'{statistics.median(ratio):>11.3f} {int(det.sum()):>7}/{len(det):<2}')
    allz = np.concatenate([np.array([row[1] for row in r]) for r in rows.values()])
    allw = np.concatenate([np.array([row[2] for row in r]) for r in rows.values()])
    met = all(max(row[0] for row in r) <= 100 * target for r in rows.values())
    print(f'all keys: sandwich intervals cover {int(np.sum(allz <= Z95))}/{allz.size}, '
          f'white {int(np.sum(allw <= Z95))}/{allw.size}; Bartlett window median '
          f'{statistics.median(lags):g} samples; median fit {statistics.median(times):.1f} s '
          f'(window up to {result.window_s[1]:.1f} s); accuracy target '
          f'{100 * target:g} %: {"met" if met else "NOT met"}', flush=True)


def main() -> None:
    ap = arg_parser(__doc__)
    ap.add_argument('--seeds', type=int, default=10, help='noise seeds per case')
    ap.add_argument('--first-seed', type=int, default=0)
    ap.add_argument('--duration', type=float, default=90.0, help='s per recording')
    ap.add_argument('--rate', type=float, default=1000.0, help='DAQ rate, Hz')
    ap.add_argument('--cases', default='dry,whirl,aa', help='comma list of ' + ','.join(CASES))
    ap.add_argument('--aa-rho', type=float, default=0.9,
                    help='per-sample correlation of the aa case noise (default 0.9)')
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='bench_calibrate_'))
    print(f'load average at start: {load_average(1)}')
    for case in args.cases.split(','):
        run_case(case, range(args.first_seed, args.first_seed + args.seeds), args.duration,
                 args.rate, args.aa_rho, tmp)
    print(f'load average at end: {load_average(1)}')


if __name__ == '__main__':
    main()
