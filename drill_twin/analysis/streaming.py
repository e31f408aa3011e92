"""The offline analysis of a recording larger than memory: time segments, bounded memory.

:func:`process_streaming` gives the :class:`~drill_twin.analysis.run.RunAnalysis` that
:func:`~drill_twin.analysis.offline.process` gives of the whole loaded recording, reading
it one time segment at a time (the chunk index, :func:`~drill_twin.recording.dataset.
load_recording` of a window). Each segment is read with a margin on both sides and
filtered (zero-phase low-pass, integration) as a whole; only its core is kept, where the
filters' impulse responses have decayed from the margin's ends. Statistics, Welch PSDs,
orbit metrics and stream sampling are merged across segments
(:mod:`drill_twin.analysis.accumulate`); figures get min/max envelopes of the whole window
and the last ``ORBIT_TAIL_S`` of the span at full rate. What is kept whole: the drive topics
(100 Hz) and, when recorded, /twin/innovation. Bounds and measurements: docs/design.md,
Analysis, "Bounded memory".
"""
from __future__ import annotations

import math
import os
from typing import Callable, Optional
import warnings

import numpy as np

from drill_twin.analysis.accumulate import (Frames, percentile, Spill, spilled_orbit_metrics,
                                            Stats, Welch)
from drill_twin.analysis.budget import filter_margin_s, MIN_SEGMENT_S, SEGMENT_S
from drill_twin.analysis.estimation import estimation_summary, ORBIT_TAIL_S
from drill_twin.analysis.figures import MAX_LINE_POINTS
from drill_twin.analysis.offline import (choose_skip, compare_integrated_orbit, default_label,
                                         drive_speed, drive_summary, ORBITS,
                                         processing_record, speed_varies)
from drill_twin.analysis.run import (AnalysisSettings, ForceSummary, OrbitSummary,
                                     RunAnalysis, Series, SignalSummary, Spectrogram,
                                     WindowSummary)
from drill_twin.analysis.series import build_series
from drill_twin.contract import TOPICS
from drill_twin.errors import AnalysisError
from drill_twin.recording.dataset import (DatasetWarning, GAP_FACTOR, load_recording, Recording,
                                          recording_window, StreamSummary)
from drill_twin.signals.metrics import spectrum_metrics, whirl_metrics
from drill_twin.signals.spectra import SPECTROGRAM_SEGMENT_S, welch_segments

#: Series of the orbits (their grids keep the span's last seconds at full rate).
ORBIT_SERIES = frozenset(n for _, pair in ORBITS for n in pair)
#: Spectrogram columns kept at most (adjacent columns averaged).
MAX_SPECTROGRAM_COLUMNS = 1200


class _Signal:
    """What is accumulated of one series: statistics, PSD and the points for the figures."""

    def __init__(self, s: Series, settings: AnalysisSettings) -> None:
        self.head = s
        nperseg, noverlap = welch_segments(s.fs, None, settings.psd_segment_s,
                                           settings.psd_overlap)
        self.stats, self.welch = Stats(), Welch(s.fs, nperseg, noverlap, settings.psd_window)
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.n_span = 0

    def add(self, s: Series, core: np.ndarray, keep: np.ndarray) -> None:
        y = s.y[core & s.span]
        self.n_span += y.size
        self.stats.add(y)
        self.welch.add(y)
        self.parts.append((s.t_s[keep], s.y[keep], s.raw[keep]))

    def series(self, span: tuple[float, float]) -> Series:
        t, y, raw = (np.concatenate([p[i] for p in self.parts]) for i in range(3))
        h = self.head
        return Series(h.name, h.label, h.unit, h.source, t, y, raw,
                      (t >= span[0]) & (t <= span[1]), h.fs, h.filtered)


class _Figure:
    """Which samples of one time grid the figures get: the min and max of every series on
    it per bucket of ``bucket`` samples, and (grids of an orbit) every sample from
    ``tail_from`` on: the orbit figure and the estimator's orbit draw the last
    ``ORBIT_TAIL_S`` of the span. The envelope of such a grid holds about ``TAIL_DENSITY``
    times as many samples as its tail, so that a plot's envelope by sample count stays
    even in time; another grid's about ``MAX_LINE_POINTS``."""

    TAIL_DENSITY = 10

    def __init__(self, fs: float, window: tuple[float, float], tail_from: float,
                 orbit: bool, n_series: int) -> None:
        self.tail_from = tail_from if orbit else math.inf
        picks = 2 * n_series                      # samples kept per bucket at most
        if orbit:
            tail_n = max((window[1] - tail_from) * fs, 1.0)
            early_n = max((tail_from - window[0]) * fs, 1.0)
            self.bucket = max(1, math.ceil(picks * early_n / (self.TAIL_DENSITY * tail_n)))
        else:
            self.bucket = max(1, math.ceil((window[1] - window[0]) * fs * picks
                                           / MAX_LINE_POINTS))

    def keep(self, t_s: np.ndarray, ys: list[np.ndarray], core: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(core)
        early = idx[t_s[idx] < self.tail_from]
        late = idx[t_s[idx] >= self.tail_from]
        if early.size <= 2 or self.bucket <= 1:
            return np.concatenate([early, late])
        m = math.ceil(early.size / self.bucket)
        pad = np.concatenate([early, np.full(m * self.bucket - early.size, early[-1])])
        pad = pad.reshape(m, self.bucket)
        rows = np.arange(m)
        picks = [early[[0, -1]]]
        for y in ys:
            vals = y[pad]
            picks += [pad[rows, vals.argmin(axis=1)], pad[rows, vals.argmax(axis=1)]]
        return np.concatenate([np.unique(np.concatenate(picks)), late])


class _StreamMeta:
    """Sample count and sampling of one topic over the window, merged across segments."""

    def __init__(self, stream) -> None:
        self.first = stream
        self.count, self.last_ns = 0, None
        self.intervals = Spill(1)
        self.reordered, self.n_dropped, self.max_gap_ns = False, 0, 0.0

    def add(self, stream, core: np.ndarray) -> None:
        t = stream.t_ns[core]
        if t.size == 0:
            return
        d = np.diff(t).astype(np.float64)
        if self.last_ns is not None:
            d = np.concatenate([[float(t[0] - self.last_ns)], d])
        if d.size:
            self.intervals.append(d)
            self.max_gap_ns = max(self.max_gap_ns, float(d.max()))
        self.count += t.size
        self.last_ns = int(t[-1])
        self.reordered |= stream.reordered
        self.n_dropped += stream.n_dropped

    def summary(self) -> StreamSummary:
        s, n = self.first, self.intervals.n
        rate, n_gaps, jitter = None, 0, 0.0
        if n:
            med = percentile(lambda: (b[:, 0] for b in self.intervals.blocks()), n, 50)
            if med > 0:
                rate = 1e9 / med
                n_gaps = sum(int(np.count_nonzero(b > GAP_FACTOR * med))
                             for b in self.intervals.blocks())
                jitter = percentile(lambda: (np.abs(b[:, 0] - med)
                                             for b in self.intervals.blocks()), n, 50) / med
        self.intervals.close()
        cols = {k: np.empty(0) for k in s.columns}
        return StreamSummary(s.topic, s.type_name, np.empty(0, np.int64), cols, s.time_source,
                             s.frame_id, rate, n_gaps, self.max_gap_ns * 1e-9, jitter,
                             self.n_dropped, self.reordered, count=self.count)


def _load(path, start: float, end: Optional[float], log: list[str], **kw) -> Recording:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        rec = load_recording(path, start, end, **kw)
    for w in caught:
        if str(w.message) not in log:
            log.append(str(w.message))
    return rec


def process_streaming(path, settings: Optional[AnalysisSettings] = None,
                      start_s: Optional[float] = None, end_s: Optional[float] = None, *,
                      segment_s: float = SEGMENT_S, label: Optional[str] = None,
                      progress: Optional[Callable[[float], None]] = None) -> RunAnalysis:
    """Analyse a recording segment by segment; the same result as ``process(load_recording(
    path, start_s, end_s), settings)`` within the bounds of docs/design.md (Analysis,
    "Bounded memory"), in memory that does not grow with the recording's length.

    Parameters
    ----------
    path : str or os.PathLike
        MCAP file or bag directory.
    settings : AnalysisSettings, optional
        Defaults: the paper's processing.
    start_s, end_s : float, optional
        Window, s from the recording start (as :func:`load_recording`).
    segment_s : float, optional
        Core length of a segment, s (each is read with :func:`filter_margin_s` on both
        sides).
    progress : callable, optional
        Called with the fraction of the window analysed.
    """
    settings = settings or AnalysisSettings()
    if not (math.isfinite(segment_s) and segment_s >= MIN_SEGMENT_S):
        raise AnalysisError(f'segment_s = {segment_s!r} is out of range: allowed a time '
                            f'>= {MIN_SEGMENT_S:g} s')
    win = recording_window(path, start_s, end_s)
    w0, w1 = win.start_s, win.end_s
    margin = filter_margin_s(settings)
    log: list[str] = []
    edges = list(np.arange(w0, w1, segment_s)) + [w1]
    if len(edges) > 2 and edges[-1] - edges[-2] < 0.5 * segment_s:
        del edges[-2]                         # no short last segment
    n_seg = len(edges) - 1

    def load_segment(k: int) -> Recording:
        lo = max(w0, edges[k] - margin)
        hi = edges[k + 1] + margin
        end = (end_s if end_s is not None else None) if hi >= w1 else hi
        return _load(path, lo, end, log)

    first = load_segment(0)
    t0 = first.t0_ns
    drive_topics = [t for t in ('/drive/state', '/drive/command') if t in win.in_file]
    drive_rec = (_load(path, start_s, end_s, log, topics=drive_topics) if drive_topics
                 else Recording(os.fspath(path), {}, t0, win.duration_s, w0, w1))
    drive_rec.t0_ns = t0
    drive_rec.window_start_s, drive_rec.window_end_s = w0, w1
    notes: list[str] = []
    drive_arr = drive_speed(drive_rec)
    varies = speed_varies(drive_rec, *(drive_arr or (None, None)), (w0, w1))
    skip, rule, settle = choose_skip(drive_rec, settings, drive_arr, varies)
    span = (w0 + skip, w1)
    drive = drive_summary(drive_rec, drive_arr, span, varies, settle, notes)
    f_sync = drive.sync_frequency_hz
    tail_from = max(span[0], span[1] - ORBIT_TAIL_S - 1.0)
    clearance = settings.clearance

    sig: dict[str, _Signal] = {}
    figs: dict[str, _Figure] = {}
    spills: dict[str, Spill] = {}
    whirl: dict[str, Welch] = {}
    beyond: dict[str, int] = {}
    contact = [0, 0]                          # samples in contact, samples
    metas: dict[str, _StreamMeta] = {}
    seg_notes: list[str] = []
    spec_parts: list[Frames] = []
    spec_name = None
    try:
        for k in range(n_seg):
            rec = first if k == 0 else load_segment(k)
            shift = (rec.t0_ns - t0) * 1e-9
            a = -math.inf if k == 0 else edges[k]
            b = math.inf if k == n_seg - 1 else edges[k + 1]
            for topic, st in rec.streams.items():
                core = (st.t_ns >= t0 + (a * 1e9 if a > -math.inf else -2 ** 62)) & (
                    st.t_ns < (t0 + b * 1e9 if b < math.inf else 2 ** 62))
                if topic not in metas:      # (setdefault would open a spill file per call)
                    metas[topic] = _StreamMeta(st)
                metas[topic].add(st, core)
            series = build_series(rec, settings, (span[0] - shift, span[1] - shift),
                                  seg_notes)
            grids: dict[int, list[Series]] = {}
            for s in series.values():
                grids.setdefault(id(s.t_s), []).append(s)
            cores = {}
            for key, members in grids.items():
                t_s = members[0].t_s + shift if shift else members[0].t_s
                for s in members:
                    s.t_s = t_s
                cores[id(t_s)] = core = (t_s >= a) & (t_s < b)
                head = members[0].name
                if head not in figs:
                    figs[head] = _Figure(members[0].fs, (w0, w1), tail_from,
                                         any(s.name in ORBIT_SERIES for s in members),
                                         len(members))
                keep = figs[head].keep(t_s, [s.y for s in members], core)
                for s in members:
                    if s.name not in sig:
                        sig[s.name] = _Signal(s, settings)
                    sig[s.name].add(s, core, keep)
            for key, (nx, ny) in ORBITS:
                if nx not in series:
                    continue
                sx, sy = series[nx], series[ny]
                sel = cores[id(sx.t_s)] & sx.span
                x, y = sx.y[sel], sy.y[sel]
                if key not in spills:
                    spills[key] = Spill(2)
                    nps, nov = welch_segments(sx.fs, None, settings.psd_segment_s,
                                              settings.psd_overlap)
                    whirl[key] = Welch(sx.fs, nps, nov, settings.psd_window, whirl=True)
                    beyond[key] = 0
                spills[key].append(np.column_stack([x, y]))
                whirl[key].add(x + 1j * y)
                beyond[key] += int(np.count_nonzero(np.hypot(x, y) > clearance))
            c = series.get('contact_force')
            if c is not None:
                cr = c.raw[cores[id(c.t_s)] & c.span]
                contact[0] += int(np.count_nonzero(cr > settings.contact_threshold_n))
                contact[1] += cr.size
            if varies:
                spec_name = spec_name or next((n for n in ('disp_x', 'accel_x', 'twin_disp_x')
                                               if n in series), None)
                if spec_name in series:
                    s = series[spec_name]
                    core = cores[id(s.t_s)]
                    if not spec_parts:
                        nps = min(round(SPECTROGRAM_SEGMENT_S * s.fs), round((w1 - w0) * s.fs))
                        cols = (w1 - w0) * s.fs / max(nps - 3 * nps // 4, 1)
                        spec_parts.append(Frames(s.fs, nps, float(s.t_s[core][0]),
                                                 math.ceil(cols / MAX_SPECTROGRAM_COLUMNS)))
                    spec_parts[0].add(s.y[core])
            del rec, series, cores
            first = None
            if progress is not None:
                progress((k + 1) / n_seg)
        for note in seg_notes:
            if note not in notes:
                notes.append(note)
        result = _finish(path, settings, win, t0, drive_rec, drive_arr, drive, varies,
                         (skip, rule), span, f_sync, sig, spills, whirl, beyond, contact,
                         metas, spec_parts, spec_name, notes, log, label)
    finally:
        for sp in spills.values():
            sp.close()
        for m in metas.values():
            m.intervals.close()
    result.processing['streaming'] = {
        'segment_s': float(segment_s), 'margin_s': margin, 'n_segments': n_seg,
        'note': 'read in time segments with margins (docs/design.md, Analysis, Bounded '
        'memory); figures from min/max envelopes and the last span seconds at full rate'}
    for text in log:
        warnings.warn(DatasetWarning(text), stacklevel=2)
    return result


def _finish(path, settings, win, t0, drive_rec, drive_arr, drive, varies, skip_rule, span,
            f_sync, sig, spills, whirl, beyond, contact, metas, spec_parts, spec_name, notes,
            log, label) -> RunAnalysis:
    path = os.fspath(path)
    if not sig:
        raise AnalysisError(f'{path}: nothing to analyse in the window {win.start_s:g}-'
                            f'{win.end_s:g} s: a signal needs at least 16 samples')
    signals: dict[str, SignalSummary] = {}
    spectra: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, acc in sig.items():
        h = acc.head
        head = dict(label=h.label, unit=h.unit, source=h.source, fs_hz=h.fs,
                    n_samples=acc.n_span, filtered=h.filtered)
        if acc.n_span == 0:
            signals[name] = SignalSummary(**head)
            continue
        stats = acc.stats.result()
        spec = acc.welch.result()
        if spec is None:
            signals[name] = SignalSummary(**head, stats=stats, psd_error=(
                f'span of {acc.n_span} samples is shorter than one {acc.welch.nperseg}-sample '
                'Welch segment (the segmented analysis does not shorten it)'))
            continue
        f, p = spec
        sm = spectrum_metrics(f, p, f_sync, n_peaks=3, n_harmonics=settings.n_harmonics)
        signals[name] = SignalSummary(**head, stats=stats, nperseg=acc.welch.nperseg,
                                      noverlap=acc.welch.noverlap, spectrum=sm,
                                      dominant_order=sm.dominant_frequency_hz / f_sync
                                      if f_sync else None)
        spectra[name] = spec
    if not spectra:
        raise AnalysisError(f'{path}: the analysis span {span[0]:g}-{span[1]:g} s is too '
                            'short for a spectrum of any signal')
    orbits: dict[str, OrbitSummary] = {}
    whirl_spec = None
    for key, (nx, _) in ORBITS:
        sp = spills.get(key)
        if sp is None or sp.n < 16 or whirl[key].result() is None:
            continue
        wf, wp = whirl[key].result()
        wm = whirl_metrics(wf, wp)
        cf = cs = None
        if 'contact_force' in sig:
            cf = contact[0] / contact[1] if contact[1] else math.nan
            cs = sig['contact_force'].head.source
        orbits[key] = OrbitSummary(
            spilled_orbit_metrics(sp, sig[nx].head.fs), wm, sig[nx].head.source,
            settings.clearance, beyond[key] / sp.n,
            abs(wm.peak_frequency_hz) / f_sync if f_sync else None, cf, cs)
        if key == 'orbit':
            whirl_spec = (wf, wp)
    compare_integrated_orbit(orbits)
    forces = {}
    for name in ('mud', 'contact'):
        acc = sig.get(f'{name}_force')
        if acc is not None and acc.n_span:
            st = acc.stats.result()
            forces[name] = ForceSummary(st.mean, st.rms, st.std, st.peak,
                                        st.std / st.mean if st.mean > 0 else None,
                                        acc.head.source)
    series = {name: acc.series(span) for name, acc in sig.items()}
    streams = {t: metas[t].summary() for t in metas}
    rec = Recording(path, streams, t0, win.duration_s, win.start_s, win.end_s,
                    tuple(t for t in TOPICS if t not in streams),
                    tuple(t for t in win.in_file if t not in TOPICS),
                    drive_rec.clock_offset_ns, log)
    estimation = None
    if '/twin/innovation' in win.in_file:
        est_rec = _load(path, win.start_s if win.start_s else None,
                        None if win.end_s >= win.duration_s else win.end_s, log,
                        topics=['/twin/innovation'])
        est_rec.t0_ns = t0
        est_rec.streams.update({t: s for t, s in streams.items() if t != '/twin/innovation'})
        estimation = estimation_summary(est_rec, series, span)
    spec_obj = None
    got = spec_parts[0].result() if spec_parts else None
    if got is not None:
        s = series[spec_name]
        spec_obj = Spectrogram(spec_name, s.label, s.unit, *got)
    skip, rule = skip_rule
    window = WindowSummary(win.start_s, win.end_s, win.end_s - win.start_s, skip, rule,
                           span[0], span[1], span[1] - span[0])
    return RunAnalysis(label or default_label(rec, drive), rec, settings, window, drive,
                       signals, orbits, forces, processing_record(settings, series), notes, series,
                       spectra, whirl_spec, drive_arr, spec_obj, f_sync, span, estimation)


__all__ = ['process_streaming']
