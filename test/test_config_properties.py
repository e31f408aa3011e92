"""Property-based checks of the configuration contract (hypothesis).

Every input either gives a configuration holding exactly that value, or fails with a
ConfigError that names the key -- never another exception, never a silently clamped value.
"""
import math

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drill_twin.cli.main import main
from drill_twin.config import Config, ConfigError, load_config, parameter_specs, parse_set

SPECS = parameter_specs()
KEYS = [k for k, _, _ in SPECS]

values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-10**20, max_value=10**20),
    st.booleans(),
    st.none(),
    st.text(max_size=12),
    st.lists(st.floats(allow_nan=False), max_size=3),
    st.sampled_from(['stator', 'chuck', 'true', 'false', '1e-3', '-0', 'inf', 'nan', '']),
)


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _assert_kept(cfg: Config, key: str, value) -> None:
    """Accepted: the stored value is the given one (numbers may be coerced, never clamped)."""
    stored = cfg.to_dict()[key]
    if isinstance(value, str):
        parsed = yaml.safe_load(value) if value.strip() else value
        assert _same(stored, value) or _same(stored, parsed) or stored == float(value), \
            (key, value, stored)
    else:
        assert _same(float(stored) if not isinstance(stored, (bool, str)) else stored,
                     float(value) if not isinstance(value, (bool, str)) else value), \
            (key, value, stored)


@settings(max_examples=400, deadline=None)
@given(key=st.sampled_from(KEYS), value=values)
def test_mapping_values_are_kept_or_refused_by_key(key, value):
    try:
        cfg = Config.from_mapping({key: value})
    except ConfigError as exc:
        assert key in str(exc)
        return
    _assert_kept(cfg, key, value)


@settings(max_examples=150, deadline=None)
@given(key=st.sampled_from(KEYS),
       text=st.one_of(st.text(max_size=15), st.floats().map(repr),
                      st.integers(-10**6, 10**6).map(str),
                      st.sampled_from(['true', 'false', 'stator', 'chuck', '1e-3', ' 2 '])))
def test_set_strings_are_kept_or_refused_by_key(key, text):
    try:
        overrides = parse_set([f'{key}={text}'])
        cfg = load_config(None, overrides)
    except ConfigError as exc:
        assert key in str(exc) or '--set' in str(exc)
        return
    _assert_kept(cfg, key, overrides[key])


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(items=st.dictionaries(st.sampled_from(KEYS), values, max_size=4))
def test_config_files_are_kept_or_refused_by_key(tmp_path, items):
    tree: dict = {}
    for key, value in items.items():
        section, name = key.split('.')
        tree.setdefault(section, {})[name] = value
    path = tmp_path / 'c.yaml'
    path.write_text(yaml.safe_dump(tree))
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        # the message names one of the keys in the file (or the file itself)
        assert any(k in str(exc) for k in items) or str(path) in str(exc)
        return
    for key, value in items.items():
        _assert_kept(cfg, key, value)


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS), text=st.text(alphabet='0123456789.-eEnaitfr', max_size=8))
def test_cli_never_tracebacks(tmp_path, capsys, key, text):
    out = tmp_path / 'x.mcap'
    if out.exists():
        out.unlink()
    rc = main(['config', '--set', f'{key}={text}'])
    err = capsys.readouterr().err
    assert rc in (0, 2)
    assert 'Traceback' not in err
    if rc == 2:
        assert key in err
