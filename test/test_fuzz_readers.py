"""Fuzzing the recording readers with damaged copies of a real ``drill-twin simulate`` file.

Hypothesis flips, overwrites, inserts, deletes and truncates bytes -- anywhere, or aimed at
the header, the chunk headers, the compressed chunk payloads, the message indexes, the
summary section or the footer -- and every reader must, within a time bound, either raise
one of our errors (:class:`DrillTwinError`: RecordingError, AnalysisError) or return a
result, with a warning when it is partial. Invariants checked on every example:

* nothing is invented: the messages read are a subset of the original ones (same topic,
  log time and CDR bytes), a load never has more samples than the original;
* nothing is lost silently: a read without a RecordingWarning returns every message.

Examples are derandomised (the same ones on every run); the fast tests take ~5-10 s each,
``-m slow`` runs many more. Outcomes are tallied with ``hypothesis.event`` (see them with
``--hypothesis-show-statistics``) and in ``OUTCOMES``, printed at the end of the module.
"""
from __future__ import annotations

import collections
import contextlib
import io
import struct
import tempfile
import threading
import warnings
from pathlib import Path

from hypothesis import event, HealthCheck, note, Phase, settings, strategies as st
from hypothesis import given
from mcap.opcode import Opcode
import pytest

from drill_twin.cli.main import main
from drill_twin.recording.dataset import load_recording
from drill_twin.errors import DrillTwinError
from drill_twin.recording.format import RecordingWarning
from drill_twin.recording.reader import iter_messages, iter_raw
from drill_twin.recording.summary import summary
from drill_twin.recording.replay import Replayer, ReplayOptions

#: Wall-time bound of one reader call, s (they take 0.01-1 s; a hang is forever).
CALL_LIMIT_S = 30.0
OUTCOMES: collections.Counter = collections.Counter()


def _fuzz_settings(n: int) -> settings:
    return settings(max_examples=n, derandomize=True, database=None, deadline=None,
                    phases=(Phase.explicit, Phase.generate),  # no shrinking: ~0.5 s/example
                    suppress_health_check=list(HealthCheck))


# --------------------------------------------------------------------------- the original

class Original:
    """A simulate recording, its record layout and what the readers return for it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = path.read_bytes()
        self.regions = _regions(self.data)
        self.raw = collections.Counter(_raw_key(r) for r in iter_raw(path))
        self.decoded = sum(1 for _ in iter_messages(path))
        self.samples = {t: len(s) for t, s in load_recording(path).streams.items()}
        self.replayed = _replay(path, [])


def _raw_key(row: tuple) -> tuple:
    topic, _type, log_ns, _pub, data, _meta = row
    return topic, log_ns, data


def _regions(data: bytes) -> dict[str, list[tuple[int, int]]]:
    """Byte ranges of the file's parts: header, chunk headers and payloads, message
    indexes, the other data records, the summary section and the footer."""
    out: dict[str, list[tuple[int, int]]] = collections.defaultdict(list)
    pos = 8
    out['header'].append((0, pos + 9 + struct.unpack_from('<Q', data, pos + 1)[0]))
    in_summary = False
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from('<BQ', data, pos)
        end = pos + 9 + length
        if opcode == Opcode.FOOTER:
            out['footer'].append((pos, len(data)))
            break
        if opcode == Opcode.CHUNK:
            head = 9 + 8 + 8 + 8 + 4 + 4 + 4 + 8  # fields before the payload ('zstd')
            out['chunk_header'].append((pos, pos + head))
            out['chunk_payload'].append((pos + head, end))
        elif opcode == Opcode.MESSAGE_INDEX:
            out['message_index'].append((pos, end))
        elif opcode == Opcode.DATA_END:
            in_summary = True
            out['summary'].append((end, len(data) - 37))
        elif not in_summary:
            out['other_data'].append((pos, end))
        pos = end
    out['anywhere'].append((0, len(data)))
    return dict(out)


@pytest.fixture(scope='module')
def original(tmp_path_factory) -> Original:
    """3 s of the virtual rig: 15 300 messages in 3 zstd chunks (~0.7 MB)."""
    path = tmp_path_factory.mktemp('fuzz') / 'run.mcap'
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(['simulate', '--duration', '3', '--out', str(path), '--no-progress']) == 0
    orig = Original(path)
    assert orig.regions['chunk_payload'] and len(orig.regions['chunk_payload']) >= 3
    return orig


def teardown_module(module) -> None:
    if OUTCOMES:
        print('\nfuzz outcomes:', ', '.join(f'{k}: {v}' for k, v in sorted(OUTCOMES.items())))


# --------------------------------------------------------------------------- damage

def positions(lo: int, hi: int) -> st.SearchStrategy[int]:
    """Byte offsets in [lo, hi): uniform (hypothesis' own integers crowd the low end), or
    within 16 bytes of either edge, where the record framing is."""
    hi = max(hi, lo + 1)
    uniform = st.randoms(use_true_random=False).map(lambda r: r.randrange(lo, hi))
    edges = st.integers(0, min(15, hi - lo - 1)).flatmap(
        lambda k: st.sampled_from([lo + k, hi - 1 - k]))
    return st.one_of(uniform, uniform, edges)


@st.composite
def damaged(draw, orig_regions: dict) -> tuple[str, object]:
    """A recipe: (description, function of the original bytes -> damaged bytes)."""
    region = draw(st.sampled_from(sorted(orig_regions)))
    lo, hi = draw(st.sampled_from(orig_regions[region]))
    hi = max(hi, lo + 1)
    at = positions(lo, hi)
    kind = draw(st.sampled_from(['flip', 'overwrite', 'insert', 'delete', 'truncate',
                                 'truncate+flip']))
    if kind == 'flip':
        flips = draw(st.lists(st.tuples(at, st.integers(0, 7)), min_size=1, max_size=6))

        def fn(b: bytearray) -> bytearray:
            for i, bit in flips:
                b[i] ^= 1 << bit
            return b
        return f'{region}: flip bits {flips}', fn
    if kind == 'overwrite':
        i, junk = draw(at), draw(st.binary(min_size=1, max_size=16))

        def fn(b: bytearray) -> bytearray:
            b[i:i + len(junk)] = junk
            return b
        return f'{region}: overwrite {junk.hex()} at {i}', fn
    if kind == 'insert':
        i, junk = draw(at), draw(st.binary(min_size=1, max_size=16))
        return f'{region}: insert {junk.hex()} at {i}', lambda b: b[:i] + junk + b[i:]
    if kind == 'delete':
        i, n = draw(at), draw(st.integers(1, 64))
        return f'{region}: delete {n} bytes at {i}', lambda b: b[:i] + b[i + n:]
    cut = draw(at)
    if kind == 'truncate':
        return f'{region}: truncate at {cut}', lambda b: b[:cut]
    i, bit = draw(positions(0, max(1, cut))), draw(st.integers(0, 7))

    def fn(b: bytearray) -> bytearray:
        b = b[:cut]
        if i < len(b):
            b[i] ^= 1 << bit
        return b
    return f'{region}: truncate at {cut}, flip bit {bit} at {i}', fn


def _write_damaged(orig: Original, recipe, directory: str) -> Path:
    desc, fn = recipe
    note(desc)
    path = Path(directory) / 'damaged.mcap'
    path.write_bytes(bytes(fn(bytearray(orig.data))))
    return path


# --------------------------------------------------------------------------- bounded calls

def bounded(what: str, fn, limit: float = CALL_LIMIT_S):
    """Run ``fn()`` in a thread with a wall-time bound.

    Returns (result or None, DrillTwinError or None, warning messages). Any other
    exception fails the test; so does running past ``limit`` (a hang; the thread is left
    behind, it is a daemon).
    """
    box: dict = {}

    def target() -> None:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            try:
                box['result'] = fn()
            except BaseException as exc:  # judged in the caller
                box['error'] = exc
        box['warnings'] = [w for w in caught]

    thread = threading.Thread(target=target, name=f'fuzz-{what}', daemon=True)
    thread.start()
    thread.join(limit)
    if thread.is_alive():
        pytest.fail(f'{what} did not finish within {limit:g} s (hang)')
    error = box.get('error')
    if error is not None and not isinstance(error, DrillTwinError):
        raise AssertionError(f'{what} raised {type(error).__name__} (not a DrillTwinError): '
                             f'{error}') from error
    if error is not None:
        assert '\n' not in str(error), f'{what}: a multi-line message: {error}'
    return box.get('result'), error, box['warnings']


def _tally(what: str, error, caught, partial: bool) -> None:
    if error is not None:
        outcome = 'error'
    elif partial:
        outcome = 'partial'
    elif caught:
        outcome = 'complete, warned'
    else:
        outcome = 'complete'
    OUTCOMES[f'{what} {outcome}'] += 1
    event(f'{what}: {outcome}')


def _recording_warned(caught) -> bool:
    return any(issubclass(w.category, RecordingWarning) for w in caught)


def check_raw(orig: Original, path: Path) -> None:
    rows, error, caught = bounded('iter_raw', lambda: [_raw_key(r) for r in iter_raw(path)])
    if error is None:
        got = collections.Counter(rows)
        assert not got - orig.raw, 'iter_raw returned messages the original does not have'
        if not _recording_warned(caught):
            assert got == orig.raw, 'messages lost without a RecordingWarning'
    _tally('iter_raw', error, caught, error is None and len(rows) < sum(orig.raw.values()))


def check_decoded(orig: Original, path: Path) -> None:
    n, error, caught = bounded('iter_messages', lambda: sum(1 for _ in iter_messages(path)))
    if error is None:
        assert n <= orig.decoded
        if not _recording_warned(caught):
            assert n == orig.decoded, 'messages lost without a RecordingWarning'
    _tally('iter_messages', error, caught, error is None and n < orig.decoded)


def check_summary(orig: Original, path: Path) -> None:
    info, error, caught = bounded('summary', lambda: summary(path))
    if error is None:
        assert info['message_count'] >= 0
        if not info['indexed']:
            assert _recording_warned(caught), 'an unindexed read without a warning'
    _tally('summary', error, caught, error is None and not info['indexed'])


def check_load(orig: Original, path: Path) -> None:
    rec, error, caught = bounded('load_recording', lambda: load_recording(path))
    partial = False
    if error is None:
        got = {t: len(s) for t, s in rec.streams.items()}
        assert all(got[t] <= orig.samples.get(t, 0) for t in got), (got, orig.samples)
        partial = got != orig.samples
        if partial:
            assert caught, 'a partial load without a warning'
    _tally('load_recording', error, caught, partial)


def _replay(path: Path, sent: list) -> int:
    """Replay 0.25 s from 0.5 s into the recording at 1000x; returns the count published."""
    r = Replayer(str(path), ReplayOptions(rate=1000.0, start_offset=0.5, duration=0.25),
                 lambda topic, type_name, data: sent.append((topic, data)))
    return sum(r.run().published.values())


def check_replay(orig: Original, path: Path) -> None:
    sent: list = []
    n, error, caught = bounded('Replayer', lambda: _replay(path, sent))
    if error is None:
        assert n == len(sent) <= orig.replayed
    _tally('Replayer', error, caught, error is None and n < orig.replayed)


def check_analyze(orig: Original, path: Path, out_dir: str) -> None:
    err = io.StringIO()

    def analyze() -> int:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            return main(['analyze', str(path), '--out', out_dir])

    rc, error, caught = bounded('analyze CLI', analyze, 2 * CALL_LIMIT_S)
    assert error is None, f'a DrillTwinError escaped cli.main: {error}'
    lines = err.getvalue().splitlines()
    assert rc in (0, 2) and 'Traceback' not in err.getvalue()
    assert all(line.startswith('drill-twin analyze: ') for line in lines), lines
    if rc == 2:
        assert lines[-1].startswith('drill-twin analyze: error: ') and str(path) in lines[-1]
    _tally('analyze CLI', None if rc == 0 else 'error', caught,
           rc == 0 and any('warning' in line for line in lines))


# --------------------------------------------------------------------------- the tests

@given(data=st.data())
@_fuzz_settings(80)
def test_cheap_readers_survive_damage(original, data):
    """iter_raw, summary and the core Replayer on damaged copies (~0.15 s per example)."""
    recipe = data.draw(damaged(original.regions), label='damage')
    with tempfile.TemporaryDirectory() as d:
        path = _write_damaged(original, recipe, d)
        check_raw(original, path)
        check_summary(original, path)
        check_replay(original, path)


@given(data=st.data())
@_fuzz_settings(30)
def test_decoding_readers_survive_damage(original, data):
    """iter_messages and load_recording on damaged copies (~0.6 s per example)."""
    recipe = data.draw(damaged(original.regions), label='damage')
    with tempfile.TemporaryDirectory() as d:
        path = _write_damaged(original, recipe, d)
        check_decoded(original, path)
        check_load(original, path)


@given(data=st.data())
@_fuzz_settings(10)
def test_analyze_cli_survives_damage(original, data):
    """``drill-twin analyze`` end to end, figures included (~1-2 s per example)."""
    recipe = data.draw(damaged(original.regions), label='damage')
    with tempfile.TemporaryDirectory() as d:
        path = _write_damaged(original, recipe, d)
        check_analyze(original, path, str(Path(d) / 'report'))


@given(data=st.data())
@_fuzz_settings(60)
def test_truncation_gives_a_warned_prefix(original, data):
    """Cut anywhere in the data section: a prefix of the messages and a warning, or an error
    when not even the first chunk survives; partial reads must happen."""
    lo, hi = original.regions['chunk_payload'][0][0], original.regions['summary'][0][0]
    boundaries = sorted({a for spans in original.regions.values() for a, _ in spans
                         if lo <= a < hi})
    near_boundary = st.tuples(st.sampled_from(boundaries), st.integers(-9, 9)).map(sum)
    cut = data.draw(st.one_of(positions(lo, hi), near_boundary), label='cut')
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / 'cut.mcap'
        path.write_bytes(original.data[:cut])
        rows, error, caught = bounded('iter_raw', lambda: [_raw_key(r) for r in iter_raw(path)])
        assert error is None and _recording_warned(caught)
        assert not collections.Counter(rows) - original.raw
        _tally('truncated iter_raw', error, caught, len(rows) < sum(original.raw.values()))
        check_load(original, path)


@pytest.mark.slow
@given(data=st.data())
@_fuzz_settings(300)
def test_every_reader_survives_damage_long(original, data):
    """The long run: every reader, the analyze CLI on one example in 10."""
    recipe = data.draw(damaged(original.regions), label='damage')
    with tempfile.TemporaryDirectory() as d:
        path = _write_damaged(original, recipe, d)
        check_raw(original, path)
        check_summary(original, path)
        check_replay(original, path)
        check_decoded(original, path)
        check_load(original, path)
        if data.draw(st.integers(0, 9), label='analyze?') == 0:
            check_analyze(original, path, str(Path(d) / 'report'))


#: readers the fuzz must drive into a partial read (the Replayer's short window and the
#: summary's counts are complete or an error far more often; not required of them)
PARTIAL_READERS = ('iter_raw', 'iter_messages', 'load_recording', 'truncated iter_raw')


def test_outcomes_include_partial_reads(original):
    """The fuzz above is only worth something if it reached the partial-read paths: every
    reader of PARTIAL_READERS that it ran returned a warned partial result at least once."""
    if not OUTCOMES:    # selected on its own: run the fast fuzz tests first
        for fuzz in (test_cheap_readers_survive_damage, test_decoding_readers_survive_damage,
                     test_truncation_gives_a_warned_prefix):
            fuzz(original=original)
    for reader in PARTIAL_READERS:
        if any(k.startswith(f'{reader} ') for k in OUTCOMES):
            assert OUTCOMES[f'{reader} partial'] > 0, (reader, dict(OUTCOMES))
    assert sum(v for k, v in OUTCOMES.items() if k.endswith('partial')) >= 5, dict(OUTCOMES)
