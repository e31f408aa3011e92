"""How much memory the in-memory analysis of a recording needs, and the segments that keep
it within a budget (``--memory-budget``): estimated from the recording's index alone.

Kept apart from :mod:`drill_twin.analysis.streaming` so that the plan, read before the
data, imports neither scipy nor matplotlib (``drill-twin analyze`` imports those in the
background while the recording loads).
"""
from __future__ import annotations

import math
from typing import Optional

from drill_twin.analysis.run import AnalysisSettings
from drill_twin.contract import TOPICS
from drill_twin.recording.dataset import recording_window

#: Decoded bytes per message of a simulate recording (170 MB of arrays for 3.06 M
#: messages, bench/README.md, bench_read.py).
BYTES_PER_MESSAGE = 56
#: Peak RSS of the in-memory ``drill-twin analyze`` over its decoded arrays (measured
#: 4.3x, bench/README.md); the in-memory path is chosen when this estimate fits the budget.
IN_MEMORY_PEAK_FACTOR = 4.3
#: Default ``--memory-budget``: 4 GiB.
DEFAULT_BUDGET_BYTES = 4 << 30
#: RSS that does not grow with the recording: imports and figures (~300 MB, measured on a
#: 60 s recording) and the segmented path's envelopes and blocks (~100 MB).
BASELINE_BYTES = 400 << 20
#: Core length of a segment, s: default, shortest and longest.
SEGMENT_S, MIN_SEGMENT_S, MAX_SEGMENT_S = 120.0, 10.0, 600.0
#: Decay of the low-pass impulse response to this fraction sets the margins ...
DECAY = 1e-16
#: ... and of the integration's high-pass to this one: the integrated series differ from
#: the whole record's by its mean and line removal anyway (measured on a 600 s recording:
#: 4.3e-6 m inside with 40 s margins, 6.0e-6 m with 20 s, 7.5e-6 m with 10 s).
INTEGRATION_DECAY = 1e-8


def filter_margin_s(settings: AnalysisSettings) -> float:
    """Margin (s) read on both sides of a segment's core: the time the slowest pole of the
    low-pass (Butterworth, ``cutoff_hz``; twice: forward and backward) takes to decay to
    ``DECAY`` (the filtered series are then equal to the bit), or that of the
    integration's drift high-pass (``integration_highpass_hz``, once) to decay to
    ``INTEGRATION_DECAY``, whichever is longer, plus 1 s."""
    def decay(corner_hz: float, order: int, to: float) -> float:
        return math.log(1 / to) / (2 * math.pi * corner_hz * math.sin(math.pi / (2 * order)))
    return 1.0 + max(2 * decay(settings.cutoff_hz, settings.order, DECAY),
                     decay(settings.integration_highpass_hz, settings.integration_order,
                           INTEGRATION_DECAY))


def decoded_bytes_estimate(path, start_s: Optional[float] = None,
                           end_s: Optional[float] = None) -> int:
    """Bytes of decoded arrays :func:`load_recording` would hold for the window (from the
    index: contract topics' message counts times ``BYTES_PER_MESSAGE``)."""
    return _window_bytes(recording_window(path, start_s, end_s))


def _window_bytes(win) -> int:
    n = sum(c for t, c in win.counts.items() if t in TOPICS)
    share = (win.end_s - win.start_s) / win.duration_s if win.duration_s > 0 else 1.0
    return int(n * share * BYTES_PER_MESSAGE)


def plan(path, budget_bytes: float, start_s: Optional[float] = None,
         end_s: Optional[float] = None, settings: Optional[AnalysisSettings] = None
         ) -> Optional[float]:
    """None when the in-memory analysis fits ``budget_bytes`` of RSS, else the core length
    (s) of the segments that do (between ``MIN_SEGMENT_S`` and ``MAX_SEGMENT_S``)."""
    win = recording_window(path, start_s, end_s)     # one read of the index
    est = _window_bytes(win)
    if IN_MEMORY_PEAK_FACTOR * est + BASELINE_BYTES <= budget_bytes:
        return None
    per_s = IN_MEMORY_PEAK_FACTOR * est / max(win.end_s - win.start_s, 1e-9)
    core = (budget_bytes - BASELINE_BYTES) / per_s - 2 * filter_margin_s(
        settings or AnalysisSettings())
    return float(min(max(core, MIN_SEGMENT_S), MAX_SEGMENT_S))


def parse_size(text: str) -> float:
    """Bytes of a size such as ``2G``, ``512M``, ``1.5GiB`` or ``800000000``; ValueError
    names the text and what is allowed."""
    units = {'': 1, 'K': 1 << 10, 'M': 1 << 20, 'G': 1 << 30, 'T': 1 << 40}
    t = text.strip().upper().removesuffix('B').removesuffix('I')
    unit = t[-1] if t and t[-1] in units else ''
    try:
        value = float(t[:-1] if unit else t) * units[unit]
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f'{text!r} is not a memory size: allowed a number > 0 with an '
                         'optional unit K, M, G or T (powers of 1024), e.g. 2G')
    return value
