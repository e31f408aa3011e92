"""The signals of the offline analysis: uniform grids, zero-phase low-pass, integration."""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from drill_twin.analysis.run import AnalysisSettings, Series
from drill_twin.errors import AnalysisError
from drill_twin.recording.dataset import Recording, Stream
from drill_twin.signals import dsp

__all__ = ['build_series']


def _grid(stream: Stream, names: Sequence[str], t0_ns: int
          ) -> tuple[np.ndarray, np.ndarray, float]:
    """Uniform grid (s from ``t0_ns``), the columns on it (gaps interpolated), fs in Hz."""
    t_ns, cols = stream.uniform(names)
    for name, col in cols.items():
        bad = ~np.isfinite(col)
        if bad.all():
            raise AnalysisError(f'{stream.topic} column {name} has no finite sample')
        if bad.any():
            ok = ~bad
            cols[name] = np.interp(np.arange(col.size), np.flatnonzero(ok), col[ok])
    return ((t_ns - t0_ns).astype(np.float64) * 1e-9,
            np.column_stack([cols[c] for c in names]), stream.fs)


def _lowpass(block: np.ndarray, fs: float, settings: AnalysisSettings, what: str,
             notes: list[str]) -> tuple[np.ndarray, bool]:
    if settings.cutoff_hz >= fs / 2:
        notes.append(f'{what}: sampled at {fs:g} Hz, below twice the {settings.cutoff_hz:g} Hz '
                     'cut-off; left unfiltered')
        return block, False
    try:
        return dsp.zero_phase_lowpass(block, fs, settings.cutoff_hz, settings.order), True
    except AnalysisError as exc:
        notes.append(f'{what}: not filtered ({exc})')
        return block, False


def _chuck_to_stator(rec: Recording, t_s: np.ndarray, ax: np.ndarray, ay: np.ndarray,
                     notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Rotate chuck-frame readings into the stator frame by the rotor angle beta."""
    ds = rec.get('/drive/state')
    if ds is None or 'phi' not in ds:
        notes.append('/rig/accel is in the rotating chuck frame but there is no /drive/state '
                     'angle to rotate it by; analysed as if in the stator frame')
        return ax, ay
    beta = np.interp(t_s, ds.t_s(rec.t0_ns), np.unwrap(ds['phi']))
    rotor = rec.get('/rig/truth') or rec.get('/twin/state')
    if rotor is not None and 'twist' in rotor:
        beta = beta + np.interp(t_s, rotor.t_s(rec.t0_ns), rotor['twist'])
        how = f'drive angle + twist from {rotor.topic}'
    else:
        how = 'drive angle only (no twist measured)'
    notes.append(f'/rig/accel rotated from the chuck frame to the stator frame by {how}')
    cb, sb = np.cos(beta), np.sin(beta)
    return cb * ax - sb * ay, sb * ax + cb * ay


def _add_pair(out: dict[str, Series], names: tuple[str, str], labels: tuple[str, str],
              unit: str, source: str, t_s: np.ndarray, raw: np.ndarray,
              filt: np.ndarray, span: tuple[float, float], fs: float, filtered: bool) -> None:
    mask = (t_s >= span[0]) & (t_s <= span[1])
    for k in range(raw.shape[1]):
        out[names[k]] = Series(names[k], labels[k], unit, source, t_s, filt[:, k],
                               raw[:, k], mask, fs, filtered)


def build_series(rec: Recording, settings: AnalysisSettings, span: tuple[float, float],
                 notes: list[str]) -> dict[str, Series]:
    """Every signal of the recording that can be analysed, filtered, by name.

    Accelerations (chuck-frame readings rotated to the stator frame), truth displacement
    and velocity, displacement and velocity integrated from the accelerometer (``disp_*``
    without truth, ``disp_int_*`` beside it), torques, mud and contact forces with their
    magnitudes, and the twin's displacement and acceleration. ``span`` in s from the
    recording start; ``notes`` receives what was left out or changed.
    """
    out: dict[str, Series] = {}
    t0 = rec.t0_ns

    def pair(topic: str, cols: tuple[str, ...], names: tuple[str, str],
             labels: tuple[str, str], unit: str, quiet: bool = False) -> Optional[tuple]:
        stream = rec.get(topic)
        if stream is None or len(stream) < 16 or not all(c in stream for c in cols):
            return None
        if not all(np.isfinite(np.asarray(stream[c], dtype=float)).any() for c in cols):
            # e.g. a measured /rig/truth (imported probe data) carries no contact force
            if not quiet:
                notes.append(f'{topic}: no {", ".join(cols)} values; not analysed')
            return None
        t_s, raw, fs = _grid(stream, cols, t0)
        if topic == '/rig/accel' and stream.frame_id == 'chuck':
            raw = np.column_stack(_chuck_to_stator(rec, t_s, raw[:, 0], raw[:, 1], notes))
        filt, ok = _lowpass(raw, fs, settings, topic, notes)
        _add_pair(out, names, labels, unit, f'{topic} {", ".join(cols)}', t_s, raw, filt,
                  span, fs, ok)
        return t_s, filt, fs, ok

    acc = pair('/rig/accel', ('ax', 'ay'), ('accel_x', 'accel_y'),
               ('acceleration x', 'acceleration y'), 'm/s^2')
    truth = pair('/rig/truth', ('x', 'y'), ('disp_x', 'disp_y'),
                 ('displacement x', 'displacement y'), 'm')
    if truth is not None:
        pair('/rig/truth', ('xd', 'yd'), ('vel_x', 'vel_y'), ('velocity x', 'velocity y'),
             'm/s')
    if acc is not None:
        t_s, a_filt, fs, ok = acc
        try:
            vel, disp = dsp.integrate_acceleration(
                a_filt, fs, highpass=settings.integration_highpass_hz,
                order=settings.integration_order)
        except AnalysisError as exc:
            notes.append(f'no displacement from /rig/accel: {exc}')
        else:
            src = (f'integrated from /rig/accel (drift high-pass '
                   f'{settings.integration_highpass_hz:g} Hz, order {settings.integration_order})')
            if truth is None:
                names_d, names_v, tag = ('disp_x', 'disp_y'), ('vel_x', 'vel_y'), ''
            else:
                names_d, names_v = ('disp_int_x', 'disp_int_y'), ('vel_int_x', 'vel_int_y')
                tag = ' (integrated)'
            _add_pair(out, names_d, (f'displacement x{tag}', f'displacement y{tag}'), 'm', src,
                      t_s, disp, disp, span, fs, ok)
            _add_pair(out, names_v, (f'velocity x{tag}', f'velocity y{tag}'), 'm/s', src,
                      t_s, vel, vel, span, fs, ok)
    pair('/rig/torque', ('tz',), ('torque', ''), ('shaft torque (strain gauge)', ''), 'N*m',
         quiet=True)
    pair('/drive/state', ('effort',), ('drive_effort', ''), ('drive reaction torque', ''), 'N*m',
         quiet=True)
    contact_src = '/twin/contact_force'
    if rec.get(contact_src) is None and rec.get('/rig/truth') is not None:
        contact_src = '/rig/truth'
    for topic, cols, name, label in (
            ('/twin/mud_force', ('fx', 'fy'), 'mud', 'mud force'),
            (contact_src, ('fx', 'fy') if contact_src != '/rig/truth'
             else ('contact_fx', 'contact_fy'), 'contact', 'contact force')):
        got = pair(topic, cols, (f'{name}_fx', f'{name}_fy'), (f'{label} x', f'{label} y'), 'N')
        if got is None:
            continue
        t_s, filt, fs, ok = got
        mag_f = np.hypot(filt[:, 0], filt[:, 1])[:, None]
        raw_c = np.column_stack([out[f'{name}_fx'].raw, out[f'{name}_fy'].raw])
        mag_r = np.hypot(raw_c[:, 0], raw_c[:, 1])[:, None]
        _add_pair(out, (f'{name}_force', ''), (f'{label} magnitude', ''), 'N',
                  f'|{topic} {cols[0]}, {cols[1]}|', t_s, mag_r, mag_f, span, fs, ok)
    pair('/twin/state', ('x', 'y'), ('twin_disp_x', 'twin_disp_y'),
         ('twin displacement x', 'twin displacement y'), 'm')
    pair('/twin/accel', ('ax', 'ay'), ('twin_accel_x', 'twin_accel_y'),
         ('twin acceleration x', 'twin acceleration y'), 'm/s^2')
    return out
