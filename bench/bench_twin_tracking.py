"""The assimilating twin against a rig with other parameters: tracking, parameters, NIS, CPU.

The rig's unbalance radius is +10 %, its mud damping -20 % and its lateral stiffness +10 %
of the twin's (config/lab.yaml). Two parts, printed as tables:

* ``model``: the estimator (drill_twin.model.estimator) on a simulated rig read through the
  virtual DAQ, 60 s at 50 and 100 rpm, the twin starting with the rig or 20 s later (its
  prior: rotor centred); the open-loop twin beside it; CPU per second of rig time, median
  of ``--repeats`` runs, filter and open-loop model in the same process.
* ``lab``: ``drill-twin lab --duration 60 --speed-rpm R --record`` with the twin
  assimilating and open loop (``--twin-set estimator.enabled=false``), the recording read
  back: /twin/state vs /rig/truth, /twin/contact_force vs /rig/truth effort, /twin/parameters
  m*e, /twin/innovation NIS windows, the share of the live analysis' statuses of the
  last 20 s that warn about the rig - twin residual, CPU of the lab process per second.

Run: ``python bench/bench_twin_tracking.py [--part model|lab|both] [--duration 60]``.
"""
from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import common  # noqa: F401  (import path)

from drill_twin.config import Config
from drill_twin.model.estimator import Estimator, nis_band
from drill_twin.model.rotor import Model
from drill_twin.model.sensors import Accelerometer, StrainGauge

RATE = 1000.0
TWIN = Config()
RIG = TWIN.replace(**{'unbalance.radius': 0.055, 'mud.damping': 0.08,
                      'shaft.lateral_stiffness': 9.9})
ME_TRUE = RIG.unbalance.mass * RIG.unbalance.radius
WINDOW = TWIN.estimator.nis_window


def tracking(t, xy, truth_xy, fn_twin, fn_rig, last_s=20.0):
    """Position error RMS / orbit RMS radius and contact-force error over the last 20 s."""
    sel = t > t[-1] - last_s
    err = np.hypot(*(xy[sel] - truth_xy[sel]).T)
    radius = np.sqrt(np.mean(np.sum(truth_xy[sel] ** 2, axis=1)))
    f_rig = float(np.mean(fn_rig[sel]))
    f_err = abs(float(np.nanmean(fn_twin[sel])) - f_rig) / f_rig if f_rig > 0 else float('nan')
    return float(np.sqrt(np.mean(err ** 2)) / radius), radius, f_rig, f_err


def nis_in_band(nis, dof, sel):
    """Fraction of consecutive ``WINDOW``-sample windows (of updated samples) in the band."""
    idx = np.flatnonzero(sel & (dof > 0))
    hits = tot = 0
    for i in range(0, len(idx) - WINDOW + 1, WINDOW):
        w = idx[i:i + WINDOW]
        lo, hi = nis_band(int(dof[w].sum()))
        hits += lo <= nis[w].sum() <= hi
        tot += 1
    return hits / tot if tot else float('nan')


def model_case(rpm, seconds, delay, repeats):
    n = int(seconds * RATE)
    t = np.arange(1, n + 1) / RATE
    omega = np.minimum(t * RIG.drive.max_acceleration, rpm * np.pi / 30)
    rig = Model(RIG, RATE, prescribed=True).advance(n, omega)
    z = np.column_stack([Accelerometer(RIG.sensors).sample(rig),
                         StrainGauge(RIG.sensors).sample(rig)])
    k0 = int(delay * RATE)
    cpus, opens = [], []
    for _ in range(repeats):
        est = Estimator(TWIN, RATE)
        est.reset(rig.phi[k0 - 1] if k0 else 0.0, omega[k0 - 1] if k0 else 0.0)
        xy = np.full((n, 2), np.nan)
        fn = np.full(n, np.nan)
        nis, dof = np.zeros(n), np.zeros(n)
        me30 = None
        c0 = time.process_time()
        for k in range(k0, n, 20):
            res = est.step(omega[k:k + 20], z[k:k + 20])
            o = res.outputs
            xy[k:k + 20] = np.column_stack([o.x, o.y])
            fn[k:k + 20] = o.normal_force
            ok = res.status == 0
            nis[k:k + 20] = np.where(ok, res.innovation[:, 6], 0.0)
            dof[k:k + 20] = np.where(ok, res.innovation[:, 7], 0.0)
            if me30 is None and t[k] >= 30.0:
                me30 = est.parameters()['unbalance.me']
        cpus.append((time.process_time() - c0) / (seconds - delay))
        c0 = time.process_time()
        free = Model(TWIN, RATE, prescribed=True)
        for k in range(0, n, 20):
            out = free.advance(min(20, n - k), omega[k:k + 20])
        opens.append((time.process_time() - c0) / seconds)
    free = Model(TWIN, RATE, prescribed=True).advance(n, omega)
    rel, radius, f_rig, f_err = tracking(t, xy, np.column_stack([rig.x, rig.y]), fn,
                                         rig.normal_force)
    open_rel, *_ = tracking(t, np.column_stack([free.x, free.y]),
                            np.column_stack([rig.x, rig.y]), free.normal_force,
                            rig.normal_force)
    steady = t > t[-1] - 20.0
    p = est.parameters()
    del out
    return dict(rpm=rpm, delay=delay, rel=rel, open_rel=open_rel, radius=radius, f_rig=f_rig,
                f_err=f_err, me30=me30['value'] / ME_TRUE - 1 if me30 else float('nan'),
                me30_std=me30['std'] / ME_TRUE if me30 else float('nan'),
                d=p['mud.damping'], kl=p['shaft.lateral_stiffness'],
                band=nis_in_band(nis, dof, steady), resets=est.counters.resets,
                gated=est.counters.gated, cpu=statistics.median(cpus),
                cpu_open=statistics.median(opens))


def part_model(args):
    print(f'model: rig e +10 %, D -20 %, k_l +10 %; {args.duration:g} s; median of '
          f'{args.repeats} runs for CPU')
    print(f'{"rpm":>4} {"late s":>6} {"pos err":>8} {"open":>7} {"orbit mm":>8} '
          f'{"F_c rig N":>9} {"F_c err":>7} {"me@30s":>8} {"±std":>6} {"D":>6} {"k_l":>6} '
          f'{"NIS ok":>6} {"resets":>6} {"gated":>6} {"CPU s/s":>8} {"open":>7}')
    for rpm in (50, 100):
        for delay in (0.0, 20.0):
            r = model_case(rpm, args.duration, delay, args.repeats)
            print(f'{rpm:>4} {delay:>6.0f} {r["rel"]:>8.2%} {r["open_rel"]:>7.0%} '
                  f'{r["radius"] * 1e3:>8.2f} {r["f_rig"]:>9.2f} {r["f_err"]:>7.2%} '
                  f'{r["me30"]:>+8.2%} {r["me30_std"]:>6.2%} {r["d"]["value"]:>6.3f} '
                  f'{r["kl"]["value"]:>6.2f} {r["band"]:>6.0%} {r["resets"]:>6} '
                  f'{r["gated"]:>6} {r["cpu"]:>8.4f} {r["cpu_open"]:>7.4f}')
            sys.stdout.flush()


def _read(rec):
    from drill_twin.contract.stamps import stamp_to_ns
    from drill_twin.recording.reader import iter_messages
    cols = {'/rig/truth': [], '/twin/state': [], '/twin/contact_force': [],
            '/twin/innovation': [], '/twin/parameters': [], '/diagnostics': []}
    for topic, _, _, _, m in iter_messages(rec, list(cols)):
        t = stamp_to_ns(m.header.stamp)
        if topic == '/diagnostics':
            cols[topic] += [(t, float('residual' in s.message)) for s in m.status
                            if 'analysis' in s.name]
        elif topic in ('/rig/truth', '/twin/state'):
            cols[topic].append((t, m.position[0], m.position[1], m.effort[0], m.effort[1]))
        elif topic == '/twin/contact_force':
            cols[topic].append((t, m.wrench.force.x, m.wrench.force.y))
        elif topic == '/twin/innovation':
            cols[topic].append((t, m.effort[0], m.effort[1], m.effort[2]))
        else:
            kv = {k.key: k.value for k in m.status[0].values}
            cols[topic].append((t, float(kv['unbalance.me']), float(kv['unbalance.me.std'])))
    return {k: np.array(v) for k, v in cols.items()}


def lab_case(rpm, duration, assimilate, tmp):
    rec = tmp / f'lab_{rpm}_{int(assimilate)}.mcap'
    cmd = [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--duration', str(duration),
           '--speed-rpm', str(rpm), '--record', str(rec), '--no-report']
    if not assimilate:
        cmd += ['--twin-set', 'estimator.enabled=false']
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 400)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        print(proc.stdout[-2000:], proc.stderr[-2000:])
        raise SystemExit(1)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    d = _read(rec)
    truth = {int(r[0]): r for r in d['/rig/truth']}
    both = [(truth[int(s[0])], s) for s in d['/twin/state'] if int(s[0]) in truth]
    tr = np.array([b[0] for b in both])
    tw = np.array([b[1] for b in both])
    t = (tr[:, 0] - tr[0, 0]) / 1e9
    cf = {int(r[0]): np.hypot(r[1], r[2]) for r in d['/twin/contact_force']}
    fn_twin = np.array([cf.get(int(s[0]), np.nan) for s in tw])
    rel, radius, f_rig, f_err = tracking(t, tw[:, 1:3], tr[:, 1:3], fn_twin,
                                         np.hypot(tr[:, 3], tr[:, 4]))
    diag = d['/diagnostics']
    late = diag[:, 0] > diag[-1, 0] - 20e9 if len(diag) else np.zeros(0, bool)
    out = dict(rpm=rpm, assimilate=assimilate, rel=rel, radius=radius, f_rig=f_rig,
               f_err=f_err, cpu=cpu / wall, wall=wall, me30=float('nan'), band=float('nan'),
               warn=float(diag[late, 1].mean()) if late.any() else float('nan'))
    if assimilate and len(d['/twin/parameters']):
        p = d['/twin/parameters']
        tp = (p[:, 0] - tr[0, 0]) / 1e9
        i = int(np.searchsorted(tp, 30.0))
        if i < len(p):
            out['me30'] = p[i, 1] / ME_TRUE - 1
        inn = d['/twin/innovation']
        ti = (inn[:, 0] - inn[0, 0]) / 1e9
        ok = inn[:, 3] == 0
        out['band'] = nis_in_band(np.where(ok, inn[:, 1], 0.0), np.where(ok, inn[:, 2], 0.0),
                                  ti > ti[-1] - 20.0)
    os.remove(rec)
    return out


def part_lab(args):
    common.isolate_ros(60, 40)
    tmp = Path(tempfile.mkdtemp(prefix='bench_twin_'))
    print(f'lab: {args.duration:g} s runs (drill-twin lab, config/lab.yaml)')
    print(f'{"rpm":>4} {"twin":>11} {"pos err":>8} {"orbit mm":>8} {"F_c rig N":>9} '
          f'{"F_c err":>7} {"me@30s":>8} {"NIS ok":>6} {"res WARN":>8} {"CPU s/s":>8} '
          f'{"wall s":>7}')
    for rpm in (50, 100):
        for assimilate in (True, False):
            r = lab_case(rpm, args.duration, assimilate, tmp)
            print(f'{rpm:>4} {"assimilate" if assimilate else "open loop":>11} '
                  f'{r["rel"]:>8.2%} {r["radius"] * 1e3:>8.2f} {r["f_rig"]:>9.2f} '
                  f'{r["f_err"]:>7.2%} {r["me30"]:>+8.2%} {r["band"]:>6.0%} '
                  f'{r["warn"]:>8.0%} {r["cpu"]:>8.3f} {r["wall"]:>7.1f}')
            sys.stdout.flush()


def main() -> int:
    ap = common.arg_parser(__doc__)
    ap.add_argument('--part', choices=('model', 'lab', 'both'), default='both')
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--repeats', type=int, default=3)
    args = ap.parse_args()
    print(f'load: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} CPUs')
    if args.part in ('model', 'both'):
        part_model(args)
    if args.part in ('lab', 'both'):
        part_lab(args)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
