"""Parametric sweeps, the paper's findings on the shipped configuration, and stability."""
import csv
import math

import pytest

from drill_twin.cli.main import main
from drill_twin.config import Config, ConfigError
from drill_twin.model.stability import (growth_rate, whirl_threshold,
                                        whirl_threshold_closed_form)
from drill_twin.studies.sweep import (COLUMNS, SweepSettings, case_config, expand_grid,
                                      run_case, run_sweep)

RPM = math.pi / 30
SETTINGS = SweepSettings(duration=60.0, transient=40.0)


@pytest.fixture(scope='module')
def paper_cases():
    """The paper's two speeds with mud, on the shipped defaults."""
    return {rpm: run_case(Config().replace(**{'drive.speed': rpm * RPM}), SETTINGS)
            for rpm in (50, 100)}


# -- the paper's findings (docs/design.md, "What the paper reports") on the shipped config ---
def test_mud_forces_much_larger_at_100_than_at_50_rpm(paper_cases):
    assert paper_cases[100]['mud_force_rms_n'] > 20 * paper_cases[50]['mud_force_rms_n']


def test_synchronous_component_dominates_at_50_not_at_100_rpm(paper_cases):
    assert paper_cases[50]['synchronous_ratio'] > 0.9
    assert abs(paper_cases[50]['dominant_frequency_hz'] - 50 / 60) < 0.05
    assert paper_cases[100]['synchronous_ratio'] < 0.1


def test_orbit_shapes(paper_cases):
    delta = Config().clearance
    low, high = paper_cases[50], paper_cases[100]
    # 50 rpm: near-circular, closer to the stator centre, lower radial extent
    assert low['mean_radius_m'] < 0.4 * delta
    assert low['aspect_ratio'] > 0.9
    assert low['whirl_direction'] == 'forward'
    assert low['max_radius_m'] < high['max_radius_m']
    # 100 rpm: a thin annulus at the stator wall, rolling backwards
    assert high['mean_radius_m'] == pytest.approx(delta, rel=0.02)
    assert high['radial_spread_m'] < 0.01 * high['mean_radius_m']
    assert high['whirl_direction'] == 'backward'
    assert high['contact_fraction'] > 0.95


def test_mud_whirl_threshold_lies_between_the_paper_speeds():
    cfg = Config()
    th = whirl_threshold(cfg)
    assert th == pytest.approx(whirl_threshold_closed_form(cfg), rel=1e-6)
    assert 50 * RPM < th < 100 * RPM
    assert growth_rate(cfg, 50 * RPM) < 0 < growth_rate(cfg, 100 * RPM)
    # without mud there is no whirl instability at any speed up to the servo limit
    assert math.isinf(whirl_threshold(cfg.replace(**{'mud.enabled': False}), 31.4))


# -- sweep mechanics ----------------------------------------------------------------------------
def test_grid_expansion_and_errors():
    keys, cases = expand_grid(['speed_rpm=20:40:3', 'mud.enabled=true,false'])
    assert keys == ['speed_rpm', 'mud.enabled']
    assert len(cases) == 6 and cases[0] == {'speed_rpm': 20.0, 'mud.enabled': True}
    assert case_config(Config(), cases[1]).mud.enabled is False
    for bad, frag in [(['rotor.mas=1'], 'not a parameter key'),
                      (['speed_rpm'], 'expected KEY=VALUES'),
                      (['speed_rpm=1:2:x'], 'START:STOP:COUNT'),
                      (['speed_rpm=1', 'speed_rpm=2'], 'given twice')]:
        with pytest.raises(ConfigError, match=frag):
            expand_grid(bad)
    keys, cases = expand_grid(['mud.velocity_ratio=0.5,1.5'])
    with pytest.raises(ConfigError, match='mud.velocity_ratio = 1.5 is out of range'):
        run_sweep(Config(), keys, cases, SETTINGS, __import__('pathlib').Path('/nonexistent'),
                  mode='serial')


def test_table_schema_and_resumption(tmp_path):
    out = tmp_path / 's.csv'
    keys, cases = expand_grid(['speed_rpm=30,60'])
    first = run_sweep(Config(), keys, cases, SETTINGS, out, mode='serial')
    with open(out, newline='') as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == ['speed_rpm'] + [c for c in COLUMNS if c != 'speed_rpm']
    assert len(table) == 2
    keys, more = expand_grid(['speed_rpm=30,60,90'])
    calls = []
    again = run_sweep(Config(), keys, more, SETTINGS, out, mode='serial',
                      progress=lambda d, t: calls.append(d))
    assert calls[0] == 2                                   # two cases reused at once
    assert [r['wall_time_s'] for r in again[:2]] == \
        pytest.approx([r['wall_time_s'] for r in first])  # read back, not re-run
    with open(out, newline='') as f:
        assert len(list(csv.DictReader(f))) == 3


@pytest.mark.slow
def test_dask_local_cluster_gives_the_serial_results(tmp_path):
    keys, cases = expand_grid(['speed_rpm=40,90', 'mud.enabled=true,false'])
    serial = run_sweep(Config(), keys, cases, SETTINGS, tmp_path / 'a.csv', mode='serial')
    dask = run_sweep(Config(), keys, cases, SETTINGS, tmp_path / 'b.csv', mode='dask',
                     workers=2)
    strip = [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in serial]
    assert strip == [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in dask]


def test_sweep_command_writes_table_and_plots(tmp_path, capsys):
    out = tmp_path / 'sweep.csv'
    rc = main(['sweep', '--grid', 'speed_rpm=50,100', '--grid', 'mud.enabled=true,false',
               '--duration', '40', '--transient', '25', '--out', str(out), '--serial',
               '--plots', str(tmp_path / 'plots'), '--no-progress'])
    assert rc == 0
    for name in ('response_vs_speed', 'mud_force_vs_speed', 'whirl_frequency_vs_speed',
                 'contact_map'):
        png = (tmp_path / 'plots' / f'{name}.png').read_bytes()
        assert png[:8] == b'\x89PNG\r\n\x1a\n' and len(png) > 5000
    assert main(['sweep', '--grid', 'speed_rpm=50', '--duration', '20', '--transient',
                 '15', '--out', str(out)]) == 2
    assert 'at least 10 s' in capsys.readouterr().err


def test_sweep_out_in_a_missing_directory_is_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / 'no_such_dir' / 'x.csv'
    assert main(['sweep', '--grid', 'speed_rpm=50', '--duration', '20', '--transient', '5',
                 '--out', str(out), '--serial', '--no-progress']) == 2
    err = capsys.readouterr().err
    assert err.count('error:') == 1 and 'does not exist' in err and 'no_such_dir' in err
    assert 'Traceback' not in err and not out.parent.exists()
