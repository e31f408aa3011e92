"""Import DAQ time series (CSV, MATLAB .mat) into contract MCAP recordings.

A YAML mapping (examples: ``examples/daq_mapping.yaml``, ``examples/torsion_mapping.yaml``)
gives the time (``time: {column: t, unit: s}`` or ``{rate: HZ}``, optional ``start_time``)
and, per topic, which column (or ``expr``: arithmetic of columns, :func:`evaluate`) feeds
which field (:data:`FIELDS`), with its ``unit`` (``contract.units.INPUT_UNITS``; a CSV may
give it in a units row) and optional calibration ``scale``. Every other column is carried
as ``/daq/<name>`` (``contract.DAQ_TOPIC``) unless listed under ``ignore``; ``extra`` names
and converts such channels. Errors name the mapping entry, the column and what was expected.

Size: one import (read, check every entry, write) is one path through this module.
"""
from __future__ import annotations

import ast
import csv
import datetime as _dt
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import yaml

from drill_twin.contract import CONTRACT, DAQ_PREFIX, DAQ_TOPIC, TOPICS
from drill_twin.contract.messages import encoder
from drill_twin.contract.units import INPUT_UNITS as UNITS, NS_PER_S, quantity
from drill_twin.errors import DrillTwinError

#: Stamps must fit builtin_interfaces/Time (int32 seconds) and MCAP (unsigned) log times.
MAX_STAMP_NS = (2 ** 31 - 1) * NS_PER_S

#: topic -> mapping field -> the contract column it fills
FIELDS: dict[str, dict[str, str]] = {
    '/rig/accel': {'x': 'ax', 'y': 'ay'},
    '/twin/accel': {'x': 'ax', 'y': 'ay'},
    '/rig/torque': {'z': 'tz'},
    '/drive/state': {'position': 'phi', 'velocity': 'omega', 'effort': 'effort'},
    '/drive/command': {'data': 'command'},
    '/rig/truth': {'x': 'x', 'y': 'y', 'twist': 'twist', 'vx': 'xd', 'vy': 'yd',
                   'twist_rate': 'twist_rate'},
    '/twin/mud_force': {'x': 'fx', 'y': 'fy'},
    '/twin/contact_force': {'x': 'fx', 'y': 'fy'},
}
#: topics whose frame_id a mapping may set (the others keep the contract's frame)
FRAME_FROM_MAPPING = ('/rig/accel', '/twin/accel', '/twin/mud_force', '/twin/contact_force')


class ImportFailed(DrillTwinError):
    """A DAQ file or its mapping cannot be imported (the message says what and where)."""


@dataclass(frozen=True)
class Table:
    """Columns of a DAQ file as float arrays of equal length.

    ``duplicates``: column names the file has more than once (refused when used);
    ``skipped``: variables that are not numeric vectors, with what they are (.mat);
    ``units``: column -> unit given by the file (a CSV units row).
    """

    columns: dict[str, np.ndarray]
    source: str
    duplicates: frozenset = frozenset()
    skipped: Mapping[str, str] = field(default_factory=dict)
    units: Mapping[str, str] = field(default_factory=dict)

    def get(self, name: Any, where: str) -> np.ndarray:
        if isinstance(name, (int, float)) and not isinstance(name, bool):
            name = str(name)           # a YAML number naming a header such as 1 or 2.5
        if not isinstance(name, str):
            raise ImportFailed(f'{where}: column {name!r} must be a column name (a string)')
        if name in self.duplicates:
            raise ImportFailed(f'{where}: column {name!r} appears more than once in '
                               f'{self.source}; rename one of them')
        if name not in self.columns:
            avail = ', '.join(sorted(self.columns)) or 'none'
            hint = f'; {name!r} is {self.skipped[name]}' if name in self.skipped else ''
            raise ImportFailed(f'{where}: column {name!r} not found in {self.source} '
                               f'(available: {avail}{hint})')
        return self.columns[name]


def read_csv(path: Path) -> Table:
    """A CSV with a header row of column names, optionally a row of units, then numbers."""
    try:
        # utf-8-sig: Excel's "CSV UTF-8" starts with a byte-order mark
        with open(path, newline='', encoding='utf-8-sig') as f:
            sample = f.read(4096)
            f.seek(0)
            try:
                dialect = csv.Sniffer().sniff(sample, delimiters=',;\t')
            except csv.Error:
                dialect = csv.excel
            reader = csv.reader(f, dialect)
            header = next(reader, None)
            if not header:
                raise ImportFailed(f'{path}: empty CSV file (expected a header row)')
            names = [h.strip() for h in header]
            rows, units = [], {}
            for lineno, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != len(names):
                    raise ImportFailed(f'{path}, line {lineno}: {len(row)} values for '
                                       f'{len(names)} columns')
                try:
                    rows.append([float(c) for c in row])
                except ValueError:
                    if not rows and not units and not any(_is_number(c) for c in row):
                        units = {n: u.strip().strip('[]()') for n, u in zip(names, row)
                                 if u.strip()}
                        continue        # a units row below the names (LabVIEW, DIAdem...)
                    raise ImportFailed(f'{path}, line {lineno}: not a number in '
                                       f'{_short(row)}') from None
    except OSError as exc:
        raise ImportFailed(f'cannot read {path}: {exc.strerror}') from None
    except UnicodeDecodeError as exc:
        raise ImportFailed(f'{path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at '
                           f'offset {exc.start}); save it as CSV UTF-8') from None
    except csv.Error as exc:
        raise ImportFailed(f'{path}: not a readable CSV file ({exc})') from None
    if not rows:
        raise ImportFailed(f'{path}: no data rows below the header')
    data = np.array(rows, dtype=float)
    dups = frozenset(n for n in names if names.count(n) > 1)
    return Table({n: data[:, i] for i, n in enumerate(names)}, str(path), dups, units=units)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _short(row: list[str], limit: int = 200) -> str:
    text = repr(row)
    return text if len(text) <= limit else text[:limit] + '...'


def read_mat(path: Path) -> Table:
    """A MATLAB v4/v5/v7 .mat file: every numeric vector variable becomes a column."""
    from scipy.io import loadmat
    try:
        raw = loadmat(path, squeeze_me=True)
    except NotImplementedError:
        raise ImportFailed(f'{path}: MATLAB v7.3 (HDF5) files are not supported; save with '
                           f"save(..., '-v7') or export CSV") from None
    except Exception as exc:  # scipy raises anything (zlib.error, IndexError...) on bad bytes
        raise ImportFailed(f'{path}: not a readable MATLAB file ({type(exc).__name__}: '
                           f'{exc})') from None
    cols, skipped = {}, {}
    for name, value in raw.items():
        if name.startswith('__'):
            continue
        arr = np.asarray(value)
        if arr.dtype.kind in 'fiu' and arr.ndim == 1 and arr.size > 1:
            cols[name] = arr.astype(float)
        else:
            skipped[name] = f'not a numeric vector ({arr.dtype}, shape {arr.shape})'
    if not cols:
        raise ImportFailed(f'{path}: no numeric vector variables')
    return Table(cols, str(path), skipped=skipped)


def read_table(path: str | Path) -> Table:
    """Read a .csv or .mat DAQ file."""
    path = Path(path)
    if not path.exists():
        raise ImportFailed(f'{path}: no such file')
    if path.suffix.lower() == '.csv':
        return read_csv(path)
    if path.suffix.lower() == '.mat':
        return read_mat(path)
    raise ImportFailed(f'{path}: unknown file type {path.suffix!r} (expected .csv or .mat)')


def load_mapping(path: str | Path) -> dict[str, Any]:
    try:
        tree = yaml.safe_load(Path(path).read_text(encoding='utf-8'))
    except OSError as exc:
        raise ImportFailed(f'cannot read mapping {path}: {exc.strerror}') from None
    except UnicodeDecodeError:
        raise ImportFailed(f'mapping {path} is not UTF-8 text') from None
    except yaml.YAMLError as exc:  # its message spans lines; the CLI prints one
        raise ImportFailed(f'mapping {path} is not valid YAML: '
                           f'{" ".join(str(exc).split())}') from None
    if not isinstance(tree, Mapping) or 'topics' not in tree or 'time' not in tree:
        raise ImportFailed(f'mapping {path} needs a "time" entry and a "topics" mapping')
    return dict(tree)


def _factor(where: str, spec: Mapping[str, Any], kind: str,
            file_unit: Optional[str] = None) -> float:
    unit = spec.get('unit', file_unit)
    table = UNITS[kind]
    if file_unit is not None and unit != file_unit:
        raise ImportFailed(f"{where}: unit {unit!r} disagrees with the file's unit "
                           f'{file_unit!r} for that column')
    if unit is not None and not isinstance(unit, str):
        raise ImportFailed(f'{where}: unit {unit!r} must be a string; allowed for '
                           f'{kind}: {", ".join(table)}')
    if unit is None:
        raise ImportFailed(f'{where}: no unit given (allowed for {kind}: '
                           f'{", ".join(table)})')
    if unit not in table:
        other = [q for q, t in UNITS.items() if unit in t]
        hint = f' ({unit!r} is a {other[0]} unit)' if other else ''
        raise ImportFailed(f'{where}: unit {unit!r} is not a {kind} unit{hint}; '
                           f'allowed: {", ".join(table)}')
    scale = spec.get('scale', 1.0)
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or \
            not math.isfinite(scale):
        raise ImportFailed(f'{where}: scale {scale!r} must be a finite number')
    return float(scale) * table[unit]


def _time_ns(mapping: Mapping[str, Any], table: Table, n: int) -> np.ndarray:
    spec = mapping['time']
    if not isinstance(spec, Mapping):
        raise ImportFailed('time: expected {column: NAME, unit: s} or {rate: HZ}')
    start = mapping.get('start_time', 0)
    if isinstance(start, (_dt.datetime, _dt.date)):
        if not isinstance(start, _dt.datetime):
            start = _dt.datetime(start.year, start.month, start.day)
        if start.tzinfo is None:
            start = start.replace(tzinfo=_dt.timezone.utc)
        start_ns = int(start.timestamp()) * NS_PER_S
    elif isinstance(start, (int, float)) and not isinstance(start, bool) \
            and math.isfinite(start):
        start_ns = int(start * 1e9)
    else:
        raise ImportFailed(f'start_time {start!r}: expected an ISO date-time or seconds')
    if 'rate' in spec:
        rate = spec['rate']
        if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not rate > 0 \
                or not math.isfinite(rate):
            raise ImportFailed(f'time.rate {rate!r} must be a positive number of Hz')
        rel = np.arange(n) * 1e9 / rate
        _check_stamps(start_ns, float(rel[-1]) if n else 0.0, 'time.rate')
        return start_ns + np.round(rel).astype(np.int64)
    col = spec.get('column')
    if col is None:
        raise ImportFailed('time: give either column (with unit) or rate')
    with np.errstate(over='ignore', invalid='ignore'):
        t = table.get(col, 'time.column') * _factor('time', spec, 'time',
                                                    table.units.get(str(col)))
    if not np.all(np.isfinite(t)):
        bad = int(np.nonzero(~np.isfinite(t))[0][0])
        raise ImportFailed(f'time column {col!r}: non-finite value at row {bad}')
    d = np.diff(t)
    if np.any(d <= 0):
        bad = int(np.nonzero(d <= 0)[0][0])
        raise ImportFailed(f'time column {col!r} is not strictly increasing at row {bad + 1}'
                           f' ({float(t[bad])!r} s then {float(t[bad + 1])!r} s)')
    with np.errstate(over='ignore', invalid='ignore'):
        rel = (t - t[0]) * 1e9
    _check_stamps(start_ns, float(rel[-1]), f'time column {col!r}')
    return start_ns + np.round(rel).astype(np.int64)


def _check_stamps(start_ns: int, span_ns: float, where: str) -> None:
    """Refuse stamps outside [1970, 2038): int32 seconds of builtin_interfaces/Time."""
    if not (0 <= start_ns and math.isfinite(span_ns) and start_ns + span_ns <= MAX_STAMP_NS):
        raise ImportFailed(
            f'{where}: stamps from start_time ({start_ns * 1e-9:g} s) to '
            f'{(start_ns + span_ns) * 1e-9:g} s are outside 0 .. {MAX_STAMP_NS * 1e-9:g} s '
            '(1970-01-01 .. 2038-01-19, the range of a ROS 2 stamp)')


#: expression nodes :func:`evaluate` accepts, and what each binary operator does
_BINARY = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.divide}
_QUOTED = re.compile(r'`([^`]+)`')


def evaluate(expr: Any, table: Table, where: str) -> tuple[np.ndarray, list[str]]:
    """Evaluate a column expression: column names, numbers, ``+ - * /``, parentheses.

    A name that is not a Python identifier is written in backquotes (```bit speed```).
    The text is parsed with :mod:`ast` and only those node types are walked (no eval).

    Returns
    -------
    values, columns : ndarray, list of str
        The result per row (in the columns' file units) and the columns it reads.
    """
    if not isinstance(expr, str) or not expr.strip():
        raise ImportFailed(f'{where}: expr {expr!r} must be a non-empty string')
    quoted: list[str] = []

    def hold(m: re.Match) -> str:
        quoted.append(m.group(1))
        return f'_col{len(quoted) - 1}_'
    try:
        tree = ast.parse(_QUOTED.sub(hold, expr).strip(), mode='eval')
    except SyntaxError as exc:
        raise ImportFailed(f'{where}: expr {expr!r} is not valid ({exc.msg})') from None
    used: list[str] = []

    def walk(node: ast.AST) -> Any:
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](walk(node.left), walk(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            value = walk(node.operand)
            return -value if isinstance(node.op, ast.USub) else value
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
                and not isinstance(node.value, bool):
            return float(node.value)
        if isinstance(node, ast.Name):
            m = re.fullmatch(r'_col(\d+)_', node.id)
            name = quoted[int(m.group(1))] if m else node.id
            used.append(name)
            return table.get(name, where)
        raise ImportFailed(f'{where}: {ast.unparse(node)!r} is not allowed in expr {expr!r} '
                           '(allowed: column names, numbers, + - * / and parentheses)')
    with np.errstate(all='ignore'):
        try:
            values = walk(tree.body)
        except ValueError:           # numpy: operands could not be broadcast together
            raise ImportFailed(f'{where}: expr {expr!r} combines columns of unequal '
                               'lengths') from None
    if not used:
        raise ImportFailed(f'{where}: expr {expr!r} reads no column')
    return np.broadcast_to(np.asarray(values, dtype=float), table.get(used[0], where).shape), used


def _source(table: Table, spec: Any, where: str) -> tuple[np.ndarray, list[str], Optional[str]]:
    """(values, columns read, the file's unit of a single column) of a field spec."""
    if not isinstance(spec, Mapping) or ('column' in spec) == ('expr' in spec):
        raise ImportFailed(f'{where}: expected {{column: NAME, unit: UNIT}} or '
                           f'{{expr: EXPRESSION, unit: UNIT}}')
    if 'expr' in spec:
        values, used = evaluate(spec['expr'], table, where)
        return values, used, None
    values = table.get(spec['column'], where)
    name = str(spec['column'])
    return values, [name], table.units.get(name)


def _to_si(where: str, values: np.ndarray, factor: float) -> np.ndarray:
    if not np.all(np.isfinite(values)):
        bad = int(np.nonzero(~np.isfinite(values))[0][0])
        raise ImportFailed(f'{where}: non-finite value at row {bad}')
    with np.errstate(over='ignore', invalid='ignore'):
        si = values * factor
    if not np.all(np.isfinite(si)):
        bad = int(np.nonzero(~np.isfinite(si))[0][0])
        raise ImportFailed(f'{where}: value {float(values[bad])!r} at row {bad} overflows in '
                           f'the conversion to SI (x {factor:g})')
    return si


def _any_unit(where: str, spec: Mapping[str, Any], file_unit: Optional[str]) -> float:
    """Factor to SI of an extra channel: a unit of INPUT_UNITS, or none (values as they are)."""
    unit = spec.get('unit', file_unit)
    kinds = [k for k, t in UNITS.items() if unit in t]
    if kinds:
        return _factor(where, spec, kinds[0], file_unit)
    if 'unit' in spec:
        raise ImportFailed(f'{where}: unit {unit!r} is unknown (allowed: '
                           f'{", ".join(u for t in UNITS.values() for u in t)}; leave it out '
                           'to carry the values as they are)')
    return 1.0


def daq_topic(name: str) -> str:
    """``/daq/<name>`` with the characters a ROS name does not allow replaced by ``_``."""
    clean = re.sub(r'[^A-Za-z0-9_]', '_', name.strip()).strip('_') or 'channel'
    return DAQ_PREFIX + ('c' + clean if clean[0].isdigit() else clean)


@dataclass
class Prepared:
    """A checked import: SI arrays per topic and field, stamps in ns, extra channels.

    ``extras``: ``/daq/<name>`` topic -> values; ``carried``: column -> topic for the
    columns no mapping entry names (carried unconverted unless the file gives a unit);
    ``ignored``: columns the mapping's ``ignore`` list drops; ``skipped``: variables of
    the file that are not columns (.mat scalars, matrices), with what they are.
    """

    data: dict[str, dict[str, np.ndarray]]
    t_ns: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    carried: dict[str, str] = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)
    skipped: Mapping[str, str] = field(default_factory=dict)


def _names(mapping: Mapping[str, Any], key: str) -> list[str]:
    value = mapping.get(key) or []
    if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (str, int, float)) for v in value):
        raise ImportFailed(f'{key}: expected a list of column names')
    return [str(v) for v in value]


def convert(table: Table, mapping: Mapping[str, Any]) -> Prepared:
    """Validate the mapping against the table; return SI arrays per topic and field and
    the extra channels (stamps not yet set: see :func:`prepare`)."""
    topics = mapping['topics']
    if not isinstance(topics, Mapping) or not topics:
        raise ImportFailed('topics: expected a mapping of topic -> fields')
    used: list[str] = []
    out: dict[str, dict[str, np.ndarray]] = {}
    for topic, fields in topics.items():
        if topic not in FIELDS:
            raise ImportFailed(f'topics: {topic!r} cannot be imported '
                               f'(supported: {", ".join(FIELDS)})')
        if not isinstance(fields, Mapping):
            raise ImportFailed(f'{topic}: expected a mapping of field -> column spec')
        out[topic] = {}
        for name, spec in fields.items():
            if name == 'frame_id':
                if not isinstance(spec, str):
                    raise ImportFailed(f'{topic}.frame_id: {spec!r} must be a string')
                continue
            where = f'{topic}.{name}'
            if name not in FIELDS[topic]:
                raise ImportFailed(f'{where}: unknown field (allowed: '
                                   f'{", ".join(FIELDS[topic])}, frame_id)')
            values, cols, file_unit = _source(table, spec, where)
            used += cols
            column = CONTRACT[topic].column(FIELDS[topic][name])
            factor = _factor(where, spec, quantity(column.unit), file_unit)
            out[topic][name] = _to_si(f'{where} ({spec.get("column", spec.get("expr"))!r})',
                                      values, factor)
        if not out[topic]:
            raise ImportFailed(f'{topic}: no fields mapped (allowed: '
                               f'{", ".join(FIELDS[topic])})')
    time_col = mapping['time'].get('column') if isinstance(mapping['time'], Mapping) else None
    used += [str(time_col)] if isinstance(time_col, (str, int, float)) else []
    prep = Prepared(out, np.zeros(0, np.int64), ignored=_names(mapping, 'ignore'),
                    skipped=table.skipped)
    for name in prep.ignored:
        table.get(name, 'ignore')
    extra = mapping.get('extra') or {}
    if not isinstance(extra, Mapping):
        raise ImportFailed('extra: expected a mapping of channel name -> column spec')
    specs = dict(extra)
    for col in table.columns:
        if col not in used and col not in prep.ignored and col not in specs and not any(
                isinstance(s, Mapping) and s.get('column') == col for s in extra.values()):
            specs[col] = {'column': col}
            prep.carried[col] = daq_topic(col)
    for name, spec in specs.items():
        where = f'extra.{name}'
        values, cols, file_unit = _source(table, spec, where)
        used += cols
        topic = daq_topic(str(name))
        if topic in prep.extras:
            raise ImportFailed(f'{where}: two channels are carried as {topic}; name them '
                               'under extra')
        prep.extras[topic] = _to_si(where, values, _any_unit(where, spec, file_unit))
    sizes = {n: table.columns[n].size for n in used if n in table.columns}
    if len(set(sizes.values())) > 1:
        listing = ', '.join(f'{n}: {s}' for n, s in sizes.items())
        raise ImportFailed(f'{table.source}: columns have unequal lengths ({listing})')
    return prep


def prepare(path: str | Path, mapping: Mapping[str, Any]) -> Prepared:
    """Read and check everything (every error before an output file opens)."""
    table = read_table(path)
    try:
        prep = convert(table, mapping)
        n = len(next(iter(next(iter(prep.data.values())).values())))
        prep.t_ns = _time_ns(mapping, table, n)
        return prep
    except ImportFailed as exc:  # name the file in every message
        if table.source in str(exc):
            raise
        raise ImportFailed(f'{table.source}: {exc}') from None


def integrate(t_ns: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """Trapezoidal integral of ``rate`` over ``t_ns`` (ns), 0 at the first sample."""
    dt = np.diff(t_ns) * 1e-9
    return np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])


#: angles integrated from their rate when a mapping gives only the rate
INTEGRATED = {'/drive/state': ('position', 'velocity'), '/rig/truth': ('twist', 'twist_rate')}


def import_file(path: str | Path, mapping: Mapping[str, Any], sink,
                prepared: Optional[Prepared] = None) -> dict[str, int]:
    """Convert a DAQ file into contract messages written to ``sink``; returns counts.

    A ``/rig/truth`` field the mapping leaves out is NaN (not measured), another
    topic's is 0. The drive angle and the twist are integrated from their rates when
    only the rates are mapped (relative to the first sample: a DAQ gives no initial angle).
    """
    prep = prepared or prepare(path, mapping)
    t_ns = prep.t_ns
    n = t_ns.size
    counts: dict[str, int] = {}
    topics = mapping['topics']
    for topic, fields in prep.data.items():
        sink.add_channel(topic, TOPICS[topic])
        spec = topics[topic]
        frame = spec.get('frame_id') if isinstance(spec, Mapping) and \
            topic in FRAME_FROM_MAPPING else None
        angle, rate = INTEGRATED.get(topic, (None, None))
        if angle and angle not in fields and rate in fields:
            fields[angle] = integrate(t_ns, fields[rate])
        names = list(FIELDS[topic])
        block = np.full((n, len(names)), np.nan if topic == '/rig/truth' else 0.0)
        for k, name in enumerate(names):
            if name in fields:
                block[:, k] = fields[name]
        encode = encoder(topic, [FIELDS[topic][name] for name in names], frame)
        for ts, row in zip(t_ns.tolist(), block.tolist()):
            sink.write(topic, encode(ts, row), ts, ts)
        counts[topic] = n
    for topic, values in prep.extras.items():
        sink.add_channel(topic, DAQ_TOPIC.type)
        for ts, v in zip(t_ns.tolist(), values.tolist()):
            sink.write(topic, {'data': v}, ts, ts)
        counts[topic] = n
    return counts
