"""The analysis report of recordings holding only some contract topics (DAQ imports)."""
import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.io import loadmat
from scipy.signal import welch

from drill_twin.cli.main import main

EX = Path(__file__).resolve().parents[1] / 'examples'


def _csv(tmp_path, columns: dict, mapping: str):
    names = list(columns)
    data = np.column_stack([columns[n] for n in names])
    src = tmp_path / 'd.csv'
    np.savetxt(src, data, delimiter=',', header=','.join(names), comments='', fmt='%.9g')
    (tmp_path / 'm.yaml').write_text(mapping)
    return src, tmp_path / 'm.yaml'


def _lateral(tmp_path, kind):
    rng = np.random.default_rng(1)
    t = np.arange(0, 40, 1 / 250)
    w = 2 * np.pi * 50 / 60
    if kind == 'accel':
        cols = {'t': t, 'ax': -w**2 * 2e-3 * np.cos(w * t) / 9.81 + rng.normal(0, 1e-4, t.size),
                'ay': -w**2 * 2e-3 * np.sin(w * t) / 9.81}
        fields = '/rig/accel: {x: {column: ax, unit: g}, y: {column: ay, unit: g}}'
    else:
        cols = {'t': t, 'dx': 2 * np.cos(w * t), 'dy': 2 * np.sin(w * t)}
        fields = '/rig/truth: {x: {column: dx, unit: mm}, y: {column: dy, unit: mm}}'
    return _csv(tmp_path, cols, 'time: {column: t, unit: s}\ntopics:\n  ' + fields + '\n')


def _analyse(tmp_path, capsys, src, mapping):
    rec, out = tmp_path / 'r.mcap', tmp_path / 'report'
    assert main(['import', str(src), '--mapping', str(mapping), '--out', str(rec)]) == 0
    capsys.readouterr()
    assert main(['analyze', str(rec), '--out', str(out)]) == 0
    text = capsys.readouterr().out
    report = (out / 'report.md').read_text()
    for shown in (text, report):
        assert 'None' not in shown and not re.search(r'\bnan\b', shown.lower())
        assert not re.search(r'\s-\s*Hz', shown), shown
    table = report.split('## Key numbers')[1].split('## Figures')[0]
    rows = [line.split('|')[1:-1] for line in table.splitlines() if line.startswith('| ')]
    return text, report, rows[1:], json.loads((out / 'summary.json').read_text())['runs'][0]


def test_torsion_only_leads_with_the_stick_slip_frequency(tmp_path, capsys):
    text, report, rows, run = _analyse(tmp_path, capsys, EX / 'daq_torsion.mat',
                                       EX / 'torsion_mapping.yaml')
    raw = loadmat(EX / 'daq_torsion.mat', squeeze_me=True)
    f, p = welch(raw['bit_torque'] - raw['bit_torque'].mean(), fs=1000, nperseg=10000)
    expected = f[np.argmax(p)]
    quantity, unit, value = (c.strip() for c in rows[0])
    assert quantity.startswith('shaft torque: dominant frequency') and unit == 'Hz'
    assert float(value) == pytest.approx(expected, abs=0.15)
    assert 'torque  dominant' in text
    assert 'Acceleration is integrated' not in report and 'Clearance' not in report
    assert '`/daq/bit_speed`, `/daq/wob`' in report          # carried, listed, not analysed


@pytest.mark.parametrize('kind', ['accel', 'truth'])
def test_lateral_subsets_read_well(tmp_path, capsys, kind):
    text, report, rows, run = _analyse(tmp_path, capsys, *_lateral(tmp_path, kind))
    assert 'samples at 250 Hz' in report
    assert ('Acceleration is integrated' in report) == (kind == 'accel')
    assert 'orbit   mean radius' in text and 'Clearance' in report
    assert run['orbit']['mean_radius_m'] == pytest.approx(2e-3, rel=0.1)
    assert not rows[0][0].strip().startswith('shaft torque')
