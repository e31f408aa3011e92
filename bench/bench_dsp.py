"""Cost of the DSP core against the 1 kHz DAQ's real-time budget (medians of repeats).

Streaming low-pass (3rd order, 20 Hz, 3 channels) per sample and in blocks, and the
offline analysis of a 60 s record (Welch PSD, integration, orbit metrics); "x real time"
is the budget divided by the cost. Run: ``python bench/bench_dsp.py [--repeats N]``.
Figures: ``bench/README.md``.
"""
import numpy as np

from common import arg_parser, median_time
from drill_twin.signals import dsp, orbit, spectra

FS = 1000.0
N_CH = 3


def main(argv=None):
    parser = arg_parser(__doc__)
    parser.add_argument('--repeats', type=int, default=7)
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    n = 6000
    x = rng.normal(0.0, 1.0, (n, N_CH)) + [1e-3, -2e-3, 9.81]
    budget_ns = 1e9 / FS

    print(f'streaming low-pass, order 3, 20 Hz, {N_CH} channels, fs = {FS:g} Hz; '
          f'median of {args.repeats}')
    print(f'{"call pattern":<28}{"ns/sample":>12}{"x real time":>14}')

    def run_step():
        filt = dsp.StreamingLowpass(FS)
        for row in x:
            filt.step(row)

    def run_process_1():
        filt = dsp.StreamingLowpass(FS)
        for i in range(n):
            filt.process(x[i:i + 1])

    def run_blocks(size):
        def run():
            filt = dsp.StreamingLowpass(FS)
            for i in range(0, n, size):
                filt.process(x[i:i + size])
        return run

    cases = [('per sample: step()', run_step),
             ('per sample: process(1 row)', run_process_1)]
    cases += [(f'blocks of {size}: process()', run_blocks(size)) for size in (10, 100, 1000)]
    for label, fn in cases:
        ns = median_time(fn, args.repeats) / n * 1e9
        print(f'{label:<28}{ns:>12.0f}{budget_ns / ns:>14.0f}')

    duration = 60.0
    t = np.arange(round(duration * FS)) / FS
    w = 2 * np.pi * 0.83
    sig = 1e-3 * np.sin(w * t) + 1e-5 * rng.standard_normal(t.size)
    acc = -1e-3 * w**2 * np.sin(w * t)
    xo, yo = 4e-3 * np.cos(w * t), 4e-3 * np.sin(w * t)
    print(f'\noffline, {duration:g} s at {FS:g} Hz; median of {args.repeats}')
    print(f'{"analysis":<28}{"ms":>12}{"x real time":>14}')
    offline = [
        ('psd (1 channel)', lambda: spectra.psd(sig, FS)),
        (f'psd ({N_CH} channels)', lambda: spectra.psd(np.c_[sig, sig, sig], FS)),
        ('integrate_acceleration', lambda: dsp.integrate_acceleration(acc, FS)),
        ('zero_phase_lowpass', lambda: dsp.zero_phase_lowpass(sig, FS)),
        ('orbit_metrics', lambda: orbit.orbit_metrics(xo, yo, fs=FS)),
    ]
    for label, fn in offline:
        s = median_time(fn, args.repeats)
        print(f'{label:<28}{s * 1e3:>12.2f}{duration / s:>14.0f}')


if __name__ == '__main__':
    main()
