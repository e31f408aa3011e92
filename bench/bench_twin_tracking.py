"""The assimilating twin against a rig with other parameters: tracking, parameters, NIS, CPU.

The rig's unbalance radius is +10 %, its mud damping -20 % and its lateral stiffness +10 %
of the twin's (config/lab.yaml). Three parts, printed as tables:

* ``model``: the estimator (drill_twin.model.estimator) on a simulated rig read through the
  virtual DAQ, 60 s at 50 and 100 rpm, the twin starting with the rig or 20 s later (its
  prior: rotor centred), the cubature filter (ckf) and the EKF side by side
  (``--methods``); the open-loop twin beside them; CPU per second of rig time, median of
  ``--repeats`` runs, filters and open-loop model in the same process.
* ``lab``: ``drill-twin lab --duration 60 --speed-rpm R --record`` with the twin
  assimilating, assimilating from 20 s on (``/twin/reset`` called 20 s after the first
  drive state: the filter restarts from its prior, an unknown initial state) and open loop
  (``--twin-set estimator.enabled=false``), the recording read back: /twin/state vs
  /rig/truth, /twin/contact_force vs /rig/truth effort, /twin/parameters m*e,
  /twin/innovation NIS windows, the share of the live analysis' statuses of the last 20 s
  that warn about the rig - twin residual, CPU of the lab process per second.
* ``replay``: ``drill-twin simulate`` of the rig (its parameters set, /rig/truth kept);
  its /drive/state, /rig/accel and /rig/torque through the estimator offline (the twin
  node's drive interpolation, no ROS timing: what the filter does with a recording), then
  ``drill-twin lab --replay`` of that file (the twin assimilates the replayed topics; the
  file has no /twin/*), both scored against the simulated /rig/truth; the replay's
  lateness and lost messages are printed (a loaded machine cannot keep up).

Run: ``python bench/bench_twin_tracking.py [--part model|lab|replay|all] [--duration 60]``.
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


def model_case(rpm, seconds, delay, repeats, method='ckf', twin_set=()):
    n = int(seconds * RATE)
    t = np.arange(1, n + 1) / RATE
    omega = np.minimum(t * RIG.drive.max_acceleration, rpm * np.pi / 30)
    rig = Model(RIG, RATE, prescribed=True).advance(n, omega)
    z = np.column_stack([Accelerometer(RIG.sensors).sample(rig),
                         StrainGauge(RIG.sensors).sample(rig)])
    k0 = int(delay * RATE)
    cpus, opens = [], []
    for _ in range(repeats):
        sets = dict(kv.split('=', 1) for kv in twin_set)
        est = Estimator(TWIN.replace(**{**sets, 'estimator.method': method}), RATE)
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
    return dict(rpm=rpm, delay=delay, method=method, rel=rel, open_rel=open_rel,
                radius=radius, f_rig=f_rig, f_err=f_err,
                me30=me30['value'] / ME_TRUE - 1 if me30 else float('nan'),
                me30_std=me30['std'] / ME_TRUE if me30 else float('nan'),
                d=p['mud.damping'], kl=p['shaft.lateral_stiffness'],
                band=nis_in_band(nis, dof, steady), resets=est.counters.resets,
                gated=est.counters.gated, cpu=statistics.median(cpus),
                cpu_open=statistics.median(opens))


def part_model(args):
    print(f'model: rig e +10 %, D -20 %, k_l +10 %; {args.duration:g} s; median of '
          f'{args.repeats} runs for CPU')
    print(f'{"rpm":>4} {"late s":>6} {"filter":>6} {"pos err":>8} {"open":>7} {"orbit mm":>8} '
          f'{"F_c rig N":>9} {"F_c err":>7} {"me@30s":>8} {"±std":>6} {"D":>6} {"k_l":>6} '
          f'{"NIS ok":>6} {"resets":>6} {"gated":>6} {"CPU s/s":>8} {"open":>7}')
    for rpm in args.rpm:
        for delay in (0.0, 20.0):
            for method in args.methods.split(','):
                r = model_case(rpm, args.duration, delay, args.repeats, method,
                               args.twin_set)
                print(f'{rpm:>4} {delay:>6.0f} {method:>6} {r["rel"]:>8.2%} '
                      f'{r["open_rel"]:>7.0%} {r["radius"] * 1e3:>8.2f} {r["f_rig"]:>9.2f} '
                      f'{r["f_err"]:>7.2%} {r["me30"]:>+8.2%} {r["me30_std"]:>6.2%} '
                      f'{r["d"]["value"]:>6.3f} {r["kl"]["value"]:>6.2f} {r["band"]:>6.0%} '
                      f'{r["resets"]:>6} {r["gated"]:>6} {r["cpu"]:>8.4f} '
                      f'{r["cpu_open"]:>7.4f}')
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


def score(d, truth_rows, assimilate, t0_ns=None):
    """Tracking, contact force, m*e at 30 s, NIS windows and WARN share of a read recording
    ``d`` (:func:`_read`) against ``truth_rows`` (/rig/truth rows, same stamps)."""
    truth = {int(r[0]): r for r in truth_rows}
    both = [(truth[int(s[0])], s) for s in d['/twin/state'] if int(s[0]) in truth]
    if len(both) < 100:
        raise SystemExit(f'only {len(both)} twin states share a stamp with /rig/truth')
    tr = np.array([b[0] for b in both])
    tw = np.array([b[1] for b in both])
    t0_ns = tr[0, 0] if t0_ns is None else t0_ns
    t = (tr[:, 0] - t0_ns) / 1e9
    cf = {int(r[0]): np.hypot(r[1], r[2]) for r in d['/twin/contact_force']}
    fn_twin = np.array([cf.get(int(s[0]), np.nan) for s in tw])
    rel, radius, f_rig, f_err = tracking(t, tw[:, 1:3], tr[:, 1:3], fn_twin,
                                         np.hypot(tr[:, 3], tr[:, 4]))
    diag = d['/diagnostics']
    late = diag[:, 0] > diag[-1, 0] - 20e9 if len(diag) else np.zeros(0, bool)
    out = dict(rel=rel, radius=radius, f_rig=f_rig, f_err=f_err, me30=float('nan'),
               band=float('nan'), paired=len(both),
               warn=float(diag[late, 1].mean()) if late.any() else float('nan'))
    if assimilate and len(d['/twin/parameters']):
        p = d['/twin/parameters']
        tp = (p[:, 0] - t0_ns) / 1e9
        i = int(np.searchsorted(tp, 30.0))
        if i < len(p):
            out['me30'] = p[i, 1] / ME_TRUE - 1
        inn = d['/twin/innovation']
        ti = (inn[:, 0] - inn[0, 0]) / 1e9
        ok = inn[:, 3] == 0
        out['band'] = nis_in_band(np.where(ok, inn[:, 1], 0.0), np.where(ok, inn[:, 2], 0.0),
                                  ti > ti[-1] - 20.0)
    return out


def _reset_twin_after(proc, seconds):
    """Call /twin/reset once ``seconds`` of /drive/state stamps have passed (the lab in
    ``proc`` runs in this process' ROS domain); the stamp of the call, ns."""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from drill_twin.contract.stamps import stamp_to_ns
    rclpy.init()
    node = rclpy.create_node('bench_late_start')
    stamps = []
    node.create_subscription(JointState, '/drive/state',
                             lambda m: stamps.append(stamp_to_ns(m.header.stamp)),
                             qos_profile_sensor_data)
    client = node.create_client(Trigger, '/twin/reset')
    future, reset_ns = None, None
    try:
        while proc.poll() is None and not (future and future.done()):
            rclpy.spin_once(node, timeout_sec=0.05)
            if future is None and stamps and stamps[-1] - stamps[0] >= seconds * 1e9:
                future, reset_ns = client.call_async(Trigger.Request()), stamps[-1]
    finally:
        node.destroy_node()
        rclpy.shutdown()
    if not (future and future.done() and future.result().success):
        raise SystemExit('/twin/reset was not answered')
    return reset_ns


def _run(cmd, duration, late=None):
    """Run a drill-twin command (optionally resetting the twin after ``late`` s); CPU of
    the child per wall second and the wall time."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reset_ns = _reset_twin_after(proc, late) if late else None
    stdout, stderr = proc.communicate(timeout=duration + 400)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        print(stdout[-2000:], stderr[-2000:])
        raise SystemExit(1)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu / wall, wall, reset_ns, stdout


def lab_case(rpm, duration, mode, tmp, twin_set=()):
    """``mode``: 'assimilate', 'late' (reset after 20 s) or 'open' (open loop)."""
    rec = tmp / f'lab_{rpm}_{mode}.mcap'
    cmd = [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--duration', str(duration),
           '--speed-rpm', str(rpm), '--record', str(rec), '--no-report']
    for kv in twin_set + (('estimator.enabled=false',) if mode == 'open' else ()):
        cmd += ['--twin-set', kv]
    cpu, wall, reset_ns, _ = _run(cmd, duration, 20.0 if mode == 'late' else None)
    d = _read(rec)
    out = score(d, d['/rig/truth'], mode != 'open', reset_ns)
    out.update(rpm=rpm, mode=mode, cpu=cpu, wall=wall)
    os.remove(rec)
    return out


def offline_replay(sim, twin_set=()):
    """The recorded instruments of ``sim`` through the estimator without ROS: the drive
    speed from /drive/state by :class:`DriveTrack` (as the twin node), the readings at the
    sample stamps, the twin's lab.yaml parameters; scored against /rig/truth."""
    from drill_twin.contract.stamps import stamp_to_ns
    from drill_twin.model.drive import DriveTrack
    from drill_twin.recording.reader import iter_messages
    track, drive_t, acc, tq, truth = DriveTrack(), [], {}, {}, {}
    for topic, _, _, _, m in iter_messages(sim, ['/drive/state', '/rig/accel', '/rig/torque',
                                                 '/rig/truth']):
        t = stamp_to_ns(m.header.stamp)
        if topic == '/drive/state':
            track.add(t, m.position[0], m.velocity[0])
            drive_t.append(t)
        elif topic == '/rig/accel':
            acc[t] = (m.linear_acceleration.x, m.linear_acceleration.y)
        elif topic == '/rig/torque':
            tq[t] = m.wrench.torque.z
        else:
            truth[t] = (m.position[0], m.position[1], m.effort[0], m.effort[1])
    ts = np.array(sorted(t for t in truth if t > drive_t[0] + 1e6))
    z = np.array([[*acc.get(t, (np.nan, np.nan)), tq.get(t, np.nan)] for t in ts])
    tr = np.array([truth[t] for t in ts])
    omega = track.omega_at(ts)
    sets = dict(kv.split('=', 1) for kv in twin_set)
    est = Estimator(TWIN.replace(**sets), RATE)
    t_prev = np.array([ts[0] - 10 ** 6])
    est.reset(track.phi_at(int(t_prev[0])), float(track.omega_at(t_prev)[0]))
    xy, fn = np.empty((len(ts), 2)), np.empty(len(ts))
    nis, dof = np.zeros(len(ts)), np.zeros(len(ts))
    c0 = time.process_time()
    for k in range(0, len(ts), 20):
        res = est.step(omega[k:k + 20], z[k:k + 20])
        xy[k:k + 20] = np.column_stack([res.outputs.x, res.outputs.y])
        fn[k:k + 20] = res.outputs.normal_force
        ok = res.status == 0
        nis[k:k + 20] = np.where(ok, res.innovation[:, 6], 0.0)
        dof[k:k + 20] = np.where(ok, res.innovation[:, 7], 0.0)
    cpu = time.process_time() - c0
    t = (ts - ts[0]) / 1e9
    rel, radius, f_rig, f_err = tracking(t, xy, tr[:, :2], fn, np.hypot(tr[:, 2], tr[:, 3]))
    return dict(rel=rel, radius=radius, f_rig=f_rig, f_err=f_err,
                me=est.parameters()['unbalance.me']['value'] / ME_TRUE - 1,
                band=nis_in_band(nis, dof, t > t[-1] - 20.0), resets=est.counters.resets,
                cpu=cpu / t[-1])


def replay_case(rpm, duration, tmp, twin_set=(), rate=1.0):
    """Simulate the rig, run its instruments through the estimator offline and replay them
    to the assimilating twin (lab --replay); score both."""
    sim, rec = tmp / f'sim_{rpm}.mcap', tmp / f'replay_{rpm}.mcap'
    rig = [f'{k}={v}' for k, v in (('unbalance.radius', RIG.unbalance.radius),
                                   ('mud.damping', RIG.mud.damping),
                                   ('shaft.lateral_stiffness', RIG.shaft.lateral_stiffness))]
    cmd = [sys.executable, '-m', 'drill_twin.cli.main', 'simulate', '--duration',
           str(duration), '--speed-rpm', str(rpm), '--out', str(sim), '--no-progress']
    for kv in rig:
        cmd += ['--set', kv]
    _run(cmd, duration)
    off = offline_replay(sim, twin_set)
    print(f'{rpm:>4} {"offline":>10} {off["rel"]:>8.2%} {off["radius"] * 1e3:>8.2f} '
          f'{off["f_rig"]:>9.2f} {off["f_err"]:>7.2%} {off["me"]:>+8.2%} {off["band"]:>6.0%} '
          f'{"(end)":>8} {off["cpu"]:>8.3f} {"":>7} {os.getloadavg()[0]:>5.1f}   resets '
          f'{off["resets"]}')
    cmd = [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--replay', str(sim),
           '--rate', str(rate), '--record', str(rec), '--no-report']
    for kv in twin_set:
        cmd += ['--twin-set', kv]
    cpu, wall, _, stdout = _run(cmd, duration / rate)
    truth = _read(sim)['/rig/truth']
    out = score(_read(rec), truth, True)
    out.update(rpm=rpm, mode='replay', cpu=cpu, wall=wall,
               note=' '.join(line.strip() for line in stdout.splitlines()
                             if 'lateness' in line or 'LOST' in line))
    os.remove(sim)
    os.remove(rec)
    return out


def _print_lab(r):
    print(f'{r["rpm"]:>4} {r["mode"]:>10} {r["rel"]:>8.2%} {r["radius"] * 1e3:>8.2f} '
          f'{r["f_rig"]:>9.2f} {r["f_err"]:>7.2%} {r["me30"]:>+8.2%} {r["band"]:>6.0%} '
          f'{r["warn"]:>8.0%} {r["cpu"]:>8.3f} {r["wall"]:>7.1f} '
          f'{os.getloadavg()[0]:>5.1f}' + (f'   {r["note"]}' if r.get('note') else ''))
    sys.stdout.flush()


LAB_HEADER = (f'{"rpm":>4} {"twin":>10} {"pos err":>8} {"orbit mm":>8} {"F_c rig N":>9} '
              f'{"F_c err":>7} {"me@30s":>8} {"NIS ok":>6} {"res WARN":>8} {"CPU s/s":>8} '
              f'{"wall s":>7} {"load":>5}')


def part_lab(args):
    common.isolate_ros(60, 40)
    tmp = Path(tempfile.mkdtemp(prefix='bench_twin_'))
    print(f'lab: {args.duration:g} s runs (drill-twin lab, config/lab.yaml); late: '
          '/twin/reset 20 s after the first drive state (t and me@30s from the reset)')
    print(LAB_HEADER)
    for rpm in args.rpm:
        for mode in args.modes.split(','):
            _print_lab(lab_case(rpm, args.duration, mode, tmp, tuple(args.twin_set)))


def part_replay(args):
    common.isolate_ros(60, 40)
    tmp = Path(tempfile.mkdtemp(prefix='bench_twin_'))
    print(f'replay: drill-twin simulate {args.duration:g} s (rig parameters); its instruments '
          'through the estimator offline (DriveTrack + Estimator, no ROS; CPU per rig '
          f'second, me at the end), then drill-twin lab --replay --rate {args.replay_rate:g} '
          '(config/lab.yaml twin; CPU per wall second), vs the simulated /rig/truth')
    print(LAB_HEADER)
    for rpm in args.rpm:
        _print_lab(replay_case(rpm, args.duration, tmp, tuple(args.twin_set),
                               args.replay_rate))


def main() -> int:
    ap = common.arg_parser(__doc__)
    ap.add_argument('--part', choices=('model', 'lab', 'replay', 'all'), default='all')
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--methods', default='ckf,ekf', help='model part: filters, comma-separated')
    ap.add_argument('--modes', default='assimilate,late,open',
                    help='lab part: twin modes, comma-separated')
    ap.add_argument('--rpm', type=int, nargs='+', default=[50, 100])
    ap.add_argument('--replay-rate', type=float, default=1.0,
                    help='replay part: replay speed factor (below 1 on a loaded machine)')
    ap.add_argument('--twin-set', action='append', default=[], metavar='KEY=VALUE',
                    help='passed to the twin (estimator) of every part (repeatable)')
    args = ap.parse_args()
    print(f'load: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} CPUs')
    if args.part in ('model', 'all'):
        part_model(args)
    if args.part in ('lab', 'all'):
        part_lab(args)
    if args.part in ('replay', 'all'):
        part_replay(args)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
