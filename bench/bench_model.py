"""Twin integrator speed and accuracy, side by side with scipy's solve_ivp (one run).

Per case (50 / 100 rpm, rotor free / in contact): the fixed-step numba RK4 twin's
model-s per wall-s and RMS error against DOP853 at rtol 1e-11, and solve_ivp RK45 and
LSODA at the loosest tolerance as accurate as the twin, as a wall-time ratio.
Run: ``python bench/bench_model.py [--window 2] [--repeats 5] [--long 60]``.
Figures: ``bench/README.md``.
"""
from __future__ import annotations

import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp

from common import arg_parser
from drill_twin.config import Config
from drill_twin.contract.units import RPM
# the compiled right-hand side is what solve_ivp is handed: the package keeps it private to
# model/, and only this comparison needs it outside
from drill_twin.model import _numba_kernels as K
from drill_twin.model import physics as P
from drill_twin.model.rotor import Model


def _settled_state(cfg: Config, omega: float, settle_s: float) -> np.ndarray:
    """State after a lab-like start: from rest, the servo ramping up to ``omega``."""
    m = Model(cfg, sample_rate=1000.0)
    m.advance(int(settle_s * 1000), omega)
    return m.state.copy()


def _cases():
    base = Config()
    contact_50 = base.replace(**{'unbalance.radius': 0.075, 'shaft.lateral_stiffness': 25.0})
    return [
        ('50 rpm, mud, free', base, 50 * RPM, None),
        ('50 rpm, in contact', contact_50, 50 * RPM, None),
        ('100 rpm, dry, free', base.replace(**{'mud.enabled': False}), 100 * RPM, None),
        ('100 rpm, mud, in contact', base, 100 * RPM, None),
    ]


def _twin(cfg, s0, omega, window, fs=1000.0):
    m = Model(cfg, sample_rate=fs)
    m.reset(s0)
    t0 = time.perf_counter()
    out = m.advance(int(window * fs), omega)
    return time.perf_counter() - t0, np.column_stack([out.x, out.y]), out


def _ivp(cfg, s0, omega, window, method, rtol, atol, fs=1000.0, numpy_rhs=False):
    p = Model(cfg).params
    ds = np.empty(8)

    def f(_t, s):
        K.rhs(s, p, omega, ds)
        return ds.copy()

    if numpy_rhs:
        def f(_t, s):  # noqa: F811 -- the plain-NumPy reference right-hand side
            return P.rhs_reference(s, p, omega)

    t_eval = (np.arange(int(window * fs)) + 1) / fs
    t0 = time.perf_counter()
    sol = solve_ivp(f, (0, window), s0, method=method, rtol=rtol, atol=atol, t_eval=t_eval)
    wall = time.perf_counter() - t0
    if not sol.success:
        return wall, None, sol.nfev
    return wall, sol.y[:2].T, sol.nfev


def main() -> None:
    ap = arg_parser(__doc__)
    ap.add_argument('--window', type=float, default=2.0, help='compared run length, s')
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--long', type=float, default=60.0, help='twin speed run length, s')
    args = ap.parse_args()
    Model(Config())  # warm kernels
    print(f'{"case":<34} {"twin model-s/s":>14} {"twin err m":>10} '
          f'{"RK45 rtol":>9} {"RK45 x":>7} {"(np rhs)":>8} {"LSODA rtol":>10} {"LSODA x":>7}')
    for name, cfg, omega, _ in _cases():
        s0 = _settled_state(cfg, omega, 30.0)
        # speed of the twin over a long run (medians of repeats)
        speeds = []
        for _ in range(args.repeats):
            wall, _, out = _twin(cfg, s0, omega, args.long)
            speeds.append(args.long / wall)
        contact = float(np.mean(out.normal_force > 0))
        # accuracy against a tight reference over the window
        _, ref, _ = _ivp(cfg, s0, omega, args.window, 'DOP853', 1e-11, 1e-14)
        walls = [_twin(cfg, s0, omega, args.window)[0] for _ in range(args.repeats)]
        twin_wall = statistics.median(walls)
        _, xy, _ = _twin(cfg, s0, omega, args.window)
        twin_err = float(np.sqrt(np.mean(np.sum((xy - ref) ** 2, axis=1))))
        row = [f'{name} ({100 * contact:.0f}% contact)',
               f'{statistics.median(speeds):14.0f}', f'{twin_err:10.1e}']
        for method in ('RK45', 'LSODA'):
            found = None
            for rtol in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11):
                wall, y, _ = _ivp(cfg, s0, omega, args.window, method, rtol, rtol * 1e-3)
                if y is None:
                    continue
                err = float(np.sqrt(np.mean(np.sum((y - ref) ** 2, axis=1))))
                if err <= twin_err:
                    w = statistics.median(
                        [wall] + [_ivp(cfg, s0, omega, args.window, method, rtol,
                                       rtol * 1e-3)[0] for _ in range(2)])
                    found = (rtol, w / twin_wall, '')
                    break
            if found is None:  # even 1e-11 is less accurate: its ratio is a lower bound
                found = (1e-11, wall / twin_wall, '>')
            row += [f'{found[0]:9.0e}', f'{found[2]}{found[1]:.0f}'.rjust(7)]
            if method == 'RK45':
                w_np = _ivp(cfg, s0, omega, args.window, method, found[0], found[0] * 1e-3,
                            numpy_rhs=True)[0]
                row.append(f'{found[2]}{w_np / twin_wall:.0f}'.rjust(8))
        print(row[0].ljust(34), *row[1:])
    print('\n"x" = solve_ivp wall time / twin wall time at equal or better accuracy '
          '(higher is better for the twin); "(np rhs)": RK45 on the plain-NumPy reference '
          'right-hand side instead of the compiled one; ">" = even rtol 1e-11 was less '
          'accurate than the twin (ratio is a lower bound). twin err: RMS rotor-position '
          'error vs DOP853 at rtol 1e-11.')


if __name__ == '__main__':
    main()
