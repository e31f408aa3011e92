"""Calibration accuracy: e, k_l, c_l from a dry run-up and D, lambda from a whirl crossing.

Records the instrument topics only (/rig/accel, /rig/torque, /drive/state: no truth, no
twin) of a rig whose parameters differ from the prior, runs ``calibrate`` and prints each
estimate, its error against the truth, its 95 % interval and whether the interval covers
the truth, over ``--seeds`` noise seeds, with the wall time per fit.
Run: ``python bench/bench_calibrate.py [--seeds N]``. Targets: e, k_l, c_l within 3 %
(90 s run-up 10 -> 60 rpm, dry), D and lambda within 5 % (90 s ramp 10 -> 100 rpm, mud).
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from common import arg_parser
from drill_twin.config import Config
from drill_twin.model.profile import SpeedProfile
from drill_twin.recording.dataset import load_recording
from drill_twin.recording.writer import McapRecorder
from drill_twin.studies.calibrate import calibrate
from drill_twin.studies.simulate import run_simulation

INSTRUMENTS = ('/rig/accel', '/rig/torque', '/drive/state')
CASES = {
    'dry run-up 10->60 rpm': (
        {'mud.enabled': False, 'unbalance.radius': 0.011, 'shaft.lateral_stiffness': 9.9,
         'shaft.lateral_damping': 0.12},
        {'mud.enabled': False, 'unbalance.radius': 0.01}, (10.0, 60.0), 0.03,
        ('unbalance.radius', 'shaft.lateral_stiffness', 'shaft.lateral_damping')),
    'whirl crossing 10->100 rpm': (
        {'unbalance.radius': 0.02, 'mud.damping': 0.08, 'mud.velocity_ratio': 0.45},
        {'unbalance.radius': 0.02}, (10.0, 100.0), 0.05, ('mud.damping', 'mud.velocity_ratio')),
}


class _Instruments:
    """Sink keeping the instrument topics only."""

    def __init__(self, rec: McapRecorder):
        self.rec = rec

    def add_channel(self, topic, type_name, qos=None):
        return self.rec.add_channel(topic, type_name, qos) if topic in INSTRUMENTS else -1

    def write(self, topic, msg, log_ns, pub_ns):
        if topic in INSTRUMENTS:
            self.rec.write(topic, msg, log_ns, pub_ns)


def main() -> None:
    ap = arg_parser(__doc__)
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--duration', type=float, default=90.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='bench_calibrate_'))
    for name, (truth, prior, ramp, target, keys) in CASES.items():
        print(f'\n{name}: fit {", ".join(keys)} (target {100 * target:g} %)')
        print(f'{"seed":>4} {"key":<26} {"truth":>9} {"estimate":>10} {"err %":>7} '
              f'{"95 % interval":>24} {"covers":>6} {"fit s":>6}')
        errors, covers, times = {k: [] for k in keys}, 0, []
        for seed in range(args.seeds):
            path = tmp / f'{name[:3]}{seed}.mcap'
            cfg = Config().replace(**{**truth, 'sensors.seed': seed})
            with McapRecorder(str(path), flush_interval_s=None) as rec:
                run_simulation(cfg, args.duration, _Instruments(rec),
                               profile=SpeedProfile.ramp_rpm(*ramp, args.duration))
            data = load_recording(path, topics=INSTRUMENTS)
            t0 = time.perf_counter()
            result = calibrate(data, Config().replace(**prior), keys)
            times.append(time.perf_counter() - t0)
            for e in result.estimates:
                err = 100 * (e.value / truth[e.key] - 1)
                lo, hi = e.interval
                ok = lo <= truth[e.key] <= hi
                covers += ok
                errors[e.key].append(abs(err))
                print(f'{seed:>4} {e.key:<26} {truth[e.key]:>9.5g} {e.value:>10.6g} '
                      f'{err:>+7.3f} {f"[{lo:.6g}, {hi:.6g}]":>24} {str(ok):>6} '
                      f'{times[-1]:>6.1f}')
        n = args.seeds * len(keys)
        print('max |error| %: ' + ', '.join(f'{k} {max(v):.3f}' for k, v in errors.items())
              + f'; intervals covering the truth: {covers}/{n}; median fit '
              f'{statistics.median(times):.1f} s (window up to {result.window_s[1]:.1f} s)')
        met = all(max(v) <= 100 * target for v in errors.values())
        print(f'target {100 * target:g} %: {"met" if met else "NOT met"}')


if __name__ == '__main__':
    main()
