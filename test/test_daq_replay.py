"""A DAQ export stamped years from now, replayed into the lab and analysed again."""
import datetime as dt
import json
from pathlib import Path

import pytest

from drill_twin.cli.main import main
from drill_twin.recording.reader import iter_messages, iter_raw
from drill_twin.recording.summary import summary

EX = Path(__file__).resolve().parents[1] / 'examples'


@pytest.mark.slow
def test_lab_replay_of_a_future_import_records_nothing_before_its_clock(tmp_path, capfd):
    start = dt.datetime.now(dt.timezone.utc).year + 7
    mapping = tmp_path / 'm.yaml'
    mapping.write_text((EX / 'torsion_mapping.yaml').read_text().replace(
        'start_time: 2018-06-01T09:30:00Z', f'start_time: {start}-06-01T09:30:00Z'))
    imported, again = tmp_path / 'daq.mcap', tmp_path / 'again.mcap'
    assert main(['import', str(EX / 'daq_torsion.mat'), '--mapping', str(mapping),
                 '--out', str(imported)]) == 0
    t0 = summary(imported)['start_ns']
    assert main(['lab', '--replay', str(imported), '--record', str(again),
                 '--no-report']) == 0
    # every recorded message (/rosout, /parameter_events, diagnostics included) lies in
    # the recording's time: none was logged at 0 before the first /clock
    logs = {}
    for topic, _, log, _, _, _ in iter_raw(again):
        logs.setdefault(topic, []).append(log)
    assert min(min(v) for v in logs.values()) >= t0 - 10**9
    first = next(iter_messages(again, ['/drive/state']))[4].header.stamp
    assert first.sec * 10**9 + first.nanosec == t0    # the first replayed message is there
    capfd.readouterr()
    assert main(['analyze', str(again), '--out', str(tmp_path / 'report')]) == 0
    assert 'analysed 5.0-20.0 s (skipped 5.0 s)' in capfd.readouterr().out
    run = json.loads((tmp_path / 'report' / 'summary.json').read_text())['runs'][0]
    assert run['window']['end_s'] == pytest.approx(20.0, abs=0.1)
    assert run['signals']['torque']['dominant_frequency_hz'] == pytest.approx(2.45, abs=0.15)
