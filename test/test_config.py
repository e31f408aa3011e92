"""The configuration contract: defaults, files, --set values and their errors."""
import ast
from pathlib import Path

import pytest

from drill_twin.config import (Config, ConfigError, defaults_yaml, load_config,
                                    parameter_specs, parse_set)

ROOT = Path(__file__).resolve().parents[1]

DESIGN_KEYS = """rotor.diameter rotor.mass rotor.inertia unbalance.mass unbalance.radius
stator.diameter shaft.lateral_stiffness shaft.lateral_damping shaft.torsional_stiffness
shaft.torsional_damping contact.stiffness contact.damping contact.friction mud.added_mass
mud.damping mud.velocity_ratio mud.stiffness mud.enabled drive.speed drive.max_speed
drive.max_acceleration drive.time_constant""".split()


def test_every_design_key_exists_with_paper_values():
    d = Config().to_dict()
    assert set(DESIGN_KEYS) <= set(d)
    paper = {'rotor.diameter': 0.16, 'rotor.mass': 0.9, 'unbalance.mass': 0.068,
             'stator.diameter': 0.19, 'shaft.torsional_stiffness': 1.0,
             'shaft.torsional_damping': 1.83e-4, 'mud.added_mass': 1.2, 'mud.damping': 0.1,
             'mud.velocity_ratio': 0.5, 'drive.speed': 5.236}
    for key, value in paper.items():
        assert d[key] == value, key


def test_every_parameter_documents_unit_range_and_source():
    for key, _, md in parameter_specs():
        assert md['unit'] and md['desc'] and md['source'], key


def test_shipped_defaults_file_matches_the_code():
    shipped = load_config(ROOT / 'config' / 'defaults.yaml')
    assert shipped == Config()
    assert (ROOT / 'config' / 'defaults.yaml').read_text() == defaults_yaml()


@pytest.mark.parametrize('key,value,fragment', [
    ('rotor.mass', -1.0, 'rotor.mass = -1.0 is out of range: allowed range (0, inf) kg'),
    ('unbalance.radius', 0.08, 'unbalance.radius = 0.08 is out of range: allowed range [0, 0.08)'),
    ('stator.diameter', 0.15, 'stator.diameter = 0.15 is out of range: allowed range (0.16, inf)'),
    ('mud.velocity_ratio', 1.2, 'mud.velocity_ratio = 1.2 is out of range: allowed range [0, 1]'),
    ('mud.velocity_ratio', -0.1, 'allowed range [0, 1]'),
    ('contact.friction', 'abc', "contact.friction = 'abc' is invalid: expected a number"),
    ('shaft.lateral_stiffness', float('nan'), 'must be finite'),
    ('drive.speed', 40.0, 'drive.speed = 40.0 is out of range'),
    ('mud.enabled', 'maybe', 'expected a boolean'),
    ('sensors.accel_frame', 'rotor', "allowed values are one of 'stator', 'chuck'"),
    ('sensors.seed', 1.5, 'expected an integer'),
])
def test_invalid_values_name_key_value_and_range(key, value, fragment):
    with pytest.raises(ConfigError) as info:
        Config.from_mapping({key: value})
    assert fragment in str(info.value)


def test_unknown_key_is_refused_with_a_hint():
    with pytest.raises(ConfigError, match=r"unknown parameter key 'shaft\.stiffnes'"):
        Config.from_mapping({'shaft.stiffnes': 1.0})
    with pytest.raises(ConfigError, match='did you mean rotor.mass, unbalance.mass'):
        Config.from_mapping({'mass': 1.0})


def test_file_then_set_overrides(tmp_path):
    f = tmp_path / 'c.yaml'
    f.write_text('mud:\n  enabled: false\n  damping: 0.3\ndrive:\n  speed: 10.472\n')
    cfg = load_config(f, parse_set(['mud.damping=0.5', 'contact.friction=2.5e-1']))
    assert cfg.mud.enabled is False
    assert cfg.mud.damping == 0.5
    assert cfg.contact.friction == 0.25
    assert cfg.drive.speed == 10.472


def test_ros_params_file_is_accepted(tmp_path):
    f = tmp_path / 'p.yaml'
    f.write_text('/**:\n  ros__parameters:\n    mud:\n      damping: 0.2\n'
                 'twin:\n  ros__parameters:\n    rotor.mass: 1.1\n')
    cfg = load_config(f)
    assert cfg.mud.damping == 0.2 and cfg.rotor.mass == 1.1


@pytest.mark.parametrize('text,fragment', [
    ('rotor: [1, 2', 'is not valid YAML'),
    ('- 1\n- 2\n', 'must hold a mapping'),
    ('rotor:\n  mass: -3\n', 'rotor.mass = -3'),
])
def test_bad_files_give_clear_errors(tmp_path, text, fragment):
    f = tmp_path / 'bad.yaml'
    f.write_text(text)
    with pytest.raises(ConfigError, match=fragment.replace('[', r'\[')):
        load_config(f)


def test_missing_file_and_bad_set_syntax(tmp_path):
    with pytest.raises(ConfigError, match='cannot read config file'):
        load_config(tmp_path / 'nope.yaml')
    with pytest.raises(ConfigError, match='expected key=value'):
        parse_set(['rotor.mass'])


def test_core_never_imports_ros():
    """core/ is the maths: it must run without ROS (CONVENTIONS: keep the split honest)."""
    offenders = []
    layers = ('contract', 'model', 'signals', 'recording', 'analysis', 'studies')
    paths = [p for layer in layers for p in (ROOT / 'drill_twin' / layer).rglob('*.py')]
    paths += list((ROOT / 'drill_twin').glob('*.py'))
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                top = name.split('.')[0]
                if top in ('rclpy', 'rosidl_runtime_py', 'rosbag2_py') or top.endswith('_msgs'):
                    offenders.append(f'{path.relative_to(ROOT)}: {name}')
    assert not offenders
