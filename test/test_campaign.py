"""Campaigns: many recordings, one table and one report each; a bad recording is a row."""
from __future__ import annotations

import csv
import json
from pathlib import Path
import shutil

import pytest

from drill_twin.analysis.run import AnalysisSettings
from drill_twin.cli.main import main
from drill_twin.studies.campaign import campaign_recordings, COLUMNS, run_campaign


@pytest.fixture(scope='module')
def recordings(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp('campaign')
    for name, rpm in (('slow', '40'), ('fast', '80')):
        assert main(['simulate', '--duration', '12', '--speed-rpm', rpm, '--out',
                     str(folder / f'{name}.mcap'), '--no-progress']) == 0
    (folder / 'broken.mcap').write_bytes(b'not a recording')
    return folder


def _table(path: Path) -> list[dict]:
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def test_cli_campaign_of_a_directory(recordings, tmp_path, capsys):
    out = tmp_path / 'out'
    assert main(['analyze', str(recordings), '--campaign', '--out', str(out), '--serial',
                 '--no-progress']) == 0
    assert '2 of 3 recordings analysed' in capsys.readouterr().out
    rows = _table(out / 'campaign.csv')
    assert [Path(r['recording']).name for r in rows] == ['broken.mcap', 'fast.mcap',
                                                        'slow.mcap']
    assert list(rows[0]) == list(COLUMNS)
    assert rows[0]['status'] == 'failed' and 'not an MCAP file' in rows[0]['error']
    for row in rows[1:]:
        assert row['status'] == 'ok' and row['error'] == ''
        doc = json.loads((Path(row['report']) / 'summary.json').read_text())
        run = doc['runs'][0]
        assert float(row['drive.mean_rpm']) == pytest.approx(run['drive']['mean_rpm'])
        assert float(row['orbit.mean_radius_m']) == run['orbit']['mean_radius_m']
        assert (Path(row['report']) / 'orbit.png').exists()
    assert float(rows[1]['drive.mean_rpm']) == pytest.approx(80, rel=1e-3)


def test_same_file_names_get_their_own_reports(recordings, tmp_path):
    other = tmp_path / 'other'
    other.mkdir()
    shutil.copy(recordings / 'slow.mcap', other / 'slow.mcap')
    rows = run_campaign(campaign_recordings([recordings / 'slow.mcap', other]),
                        tmp_path / 'out', AnalysisSettings(), mode='serial')
    assert [Path(r['report']).name for r in rows] == ['slow', 'slow_2']
    assert rows[0]['orbit.mean_radius_m'] == rows[1]['orbit.mean_radius_m']


@pytest.mark.slow
def test_dask_campaign_gives_the_serial_table(recordings, tmp_path):
    paths = campaign_recordings([recordings])
    serial = run_campaign(paths, tmp_path / 's', AnalysisSettings(), mode='serial')
    dask = run_campaign(paths, tmp_path / 'd', AnalysisSettings(), mode='dask', workers=2)
    for a, b in zip(serial, dask):
        assert {k: v for k, v in a.items() if k not in ('report', 'wall_time_s')} == \
            {k: v for k, v in b.items() if k not in ('report', 'wall_time_s')}
