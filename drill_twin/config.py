"""The configuration contract (docs/design.md, "Parameters"): every parameter in one place.

Parameters are grouped in frozen dataclasses whose field names are the public keys
(``rotor.diameter`` is ``Config.rotor.diameter``). Each field carries its unit, allowed
range, description and source as dataclass metadata; the same metadata feeds validation,
the YAML defaults file, ``--set key=value`` parsing and the ROS parameter descriptors.

Every value is checked when a section is constructed; an invalid value raises
:class:`~drill_twin.errors.ConfigError` naming the key, the value and the allowed range.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterator, Mapping

import yaml

from drill_twin.errors import ConfigError

INF = math.inf


def param_metadata(unit: str, lo: float = -INF, hi: float = INF, *, desc: str,
                   source: str = '', lo_open: bool = False, hi_open: bool = False,
                   choices: tuple | None = None, read_only: bool = False) -> dict:
    """The metadata of one parameter: unit, allowed range or choices, description, source.

    Every parameter of the package (config keys, node-only parameters, analysis settings)
    has this dict; :func:`check_value` validates against it, nodes build descriptors from it.
    """
    return dict(unit=unit, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, desc=desc,
                source=source, choices=choices, read_only=read_only)


def param_field(default: Any, unit: str, lo: float = -INF, hi: float = INF, **kw: Any) -> Any:
    """A dataclass field with its :func:`param_metadata`."""
    return field(default=default, metadata=param_metadata(unit, lo, hi, **kw))


def range_text(md: Mapping[str, Any]) -> str:
    """Human-readable allowed range of a parameter's metadata, e.g. ``'[0, 1]'``."""
    if md.get('choices'):
        return 'one of ' + ', '.join(repr(c) for c in md['choices'])
    lo, hi = md['lo'], md['hi']
    left = '(' if md['lo_open'] or lo == -INF else '['
    right = ')' if md['hi_open'] or hi == INF else ']'
    return f'{left}{lo:g}, {hi:g}{right}'


def check_value(key: str, value: Any, md: Mapping[str, Any], default: Any) -> Any:
    """Coerce ``value`` to the type of ``default`` and check it against the metadata."""
    unit = md['unit']
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ('true', 'false'):
            return value.strip().lower() == 'true'
        raise ConfigError(f'{key} = {value!r} is invalid: expected a boolean (true/false)')
    if isinstance(default, str):
        if not isinstance(value, str) or value not in md['choices']:
            raise ConfigError(
                f'{key} = {value!r} is invalid: allowed values are {range_text(md)}')
        return value
    expected = 'an integer' if isinstance(default, int) else f'a number in {unit}'
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ConfigError(f'{key} = {value!r} is invalid: expected {expected}')
    try:
        number: float = float(value)
    except ValueError:
        raise ConfigError(f'{key} = {value!r} is invalid: expected {expected}') from None
    if isinstance(default, int):
        if not math.isfinite(number) or number != int(number):
            raise ConfigError(f'{key} = {value!r} is invalid: expected an integer')
        number = int(number)
    elif not math.isfinite(number):
        raise ConfigError(f'{key} = {value!r} is invalid: must be finite, '
                          f'allowed range {range_text(md)} {unit}')
    lo, hi = md['lo'], md['hi']
    bad_lo = number <= lo if md['lo_open'] else number < lo
    bad_hi = number >= hi if md['hi_open'] else number > hi
    if bad_lo or bad_hi:
        shown_unit = '' if unit == '-' else f' {unit}'
        raise ConfigError(f'{key} = {value!r} is out of range: allowed range '
                          f'{range_text(md)}{shown_unit}')
    return number


class _Section:
    """Mixin: validate and coerce every field on construction."""

    _name = ''

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            key = f'{self._name}.{f.name}'
            value = check_value(key, getattr(self, f.name), f.metadata, f.default)
            object.__setattr__(self, f.name, value)


@dataclass(frozen=True)
class Rotor(_Section):
    """The disk (bottom-hole assembly)."""

    _name = 'rotor'
    diameter: float = param_field(0.16, 'm', 0.0, lo_open=True,
                         desc='rotor (disk) diameter D_r', source='paper Table I')
    mass: float = param_field(0.9, 'kg', 0.0, lo_open=True, desc='rotor mass m_r',
                     source='paper Table I')
    inertia: float = param_field(2.88e-3, 'kg*m^2', 0.0, lo_open=True,
                        desc='rotor polar moment of inertia J',
                        source='gap: 1/2 m_r R^2 of a solid disk (0.5*0.9*0.08^2)')


@dataclass(frozen=True)
class Unbalance(_Section):
    """Unbalance mass on the disk."""

    _name = 'unbalance'
    mass: float = param_field(0.068, 'kg', 0.0, desc='unbalance mass m', source='paper Table I')
    radius: float = param_field(0.05, 'm', 0.0, desc='unbalance radius e (must be < rotor radius)',
                       source='gap: a bolt-on mass near the disk rim; see docs/design.md')


@dataclass(frozen=True)
class Stator(_Section):
    """The rigid borehole cylinder."""

    _name = 'stator'
    diameter: float = param_field(0.19, 'm', 0.0, lo_open=True,
                         desc='stator (borehole) diameter D_s', source='paper Table I')


@dataclass(frozen=True)
class Shaft(_Section):
    """The slender drill string between top drive and disk."""

    _name = 'shaft'
    lateral_stiffness: float = param_field(9.0, 'N/m', 0.0, lo_open=True,
                                  desc='lateral stiffness k_l at the disk',
                                  source='gap: 3EI/L^3 of a 2 m, 9.2 mm aluminium cantilever; '
                                  'puts the mud-whirl threshold at 78 rpm (docs/design.md)')
    lateral_damping: float = param_field(0.1, 'N*s/m', 0.0, desc='lateral viscous damping c_l',
                                source='gap: 1.7 % of critical for the dry rotor (shaft, '
                                'chuck and joints)')
    torsional_stiffness: float = param_field(1.0, 'N*m/rad', 0.0, lo_open=True,
                                    desc='torsional stiffness K', source='paper Table I')
    torsional_damping: float = param_field(1.83e-4, 'N*m*s/rad', 0.0, desc='torsional damping C',
                                  source='paper Table I')


@dataclass(frozen=True)
class Contact(_Section):
    """Rotor-stator contact (penalty normal force + regularised Coulomb friction)."""

    _name = 'contact'
    stiffness: float = param_field(1.0e6, 'N/m', 0.0, lo_open=True, desc='contact stiffness k_s',
                          source='gap: literature value for metal-on-metal rotor rub')
    damping: float = param_field(100.0, 'N*s/m', 0.0, desc='contact damping c_s',
                        source='gap: ~3 % of critical for k_s on the rotor mass')
    friction: float = param_field(0.3, '-', 0.0, 2.0, desc='Coulomb friction coefficient mu',
                         source='gap: 0.25-0.4 for steel/aluminium in water-base mud')
    slip_velocity: float = param_field(0.05, 'm/s', 0.0, lo_open=True,
                              desc='friction regularisation: sgn(v) ~ tanh(v / slip_velocity)',
                              source='numerics: small against R*Omega = 0.42 m/s at 50 rpm; '
                              'bounds the friction stiffness (docs/design.md, Numerics)')


@dataclass(frozen=True)
class Mud(_Section):
    """Muszynska drill-mud (annular fluid) forces."""

    _name = 'mud'
    enabled: bool = param_field(True, 'bool', desc='mud in the annulus (false: dry annulus)',
                       source='paper (with and without mud)')
    added_mass: float = param_field(1.2, 'kg', 0.0, desc='mud added (hydrodynamic) mass m_f',
                           source='paper Table I')
    damping: float = param_field(0.1, 'N*s/m', 0.0, desc='mud damping D', source='paper Table I')
    velocity_ratio: float = param_field(0.5, '-', 0.0, 1.0,
                               desc='mud circumferential velocity ratio',
                               source='paper text ("close to a half")')
    stiffness: float = param_field(0.0, 'N/m', 0.0, desc='mud radial stiffness k_f',
                          source='gap: zero (no hydrostatic centring in a thin film)')
    damping_speed_coeff: float = param_field(0.0, 'N*s^2/m', 0.0,
                                    desc='optional D growth with spin: D + coeff*|Omega|',
                                    source='paper text (D grows with Omega); off by default')
    psi1: float = param_field(0.0, 'N/m', 0.0,
                     desc='nonlinear stiffness Psi1 = psi1*(|z|/delta)^2, capped at |z|=delta',
                     source='paper eq. 10 (dropped "as a first approximation"); off')
    psi2: float = param_field(0.0, 'N*s/m', 0.0,
                     desc='nonlinear damping Psi2 = psi2*(|z|/delta)^2, capped at |z|=delta',
                     source='paper eq. 10 (dropped "as a first approximation"); off')


@dataclass(frozen=True)
class Drive(_Section):
    """Velocity-controlled servo at the top of the string."""

    _name = 'drive'
    speed: float = param_field(5.236, 'rad/s', -100.0, 100.0, desc='commanded drive speed Omega_d',
                      source='paper (50 rpm)')
    max_speed: float = param_field(31.416, 'rad/s', 0.0, 100.0, lo_open=True,
                          desc='servo speed limit (|command| is refused above it)',
                          source="choice: 300 rpm, 3x the paper's highest speed")
    max_acceleration: float = param_field(10.0, 'rad/s^2', 0.0, 1000.0, lo_open=True,
                                 desc='servo ramp (acceleration) limit',
                                 source='choice: 0 to 100 rpm in about 1 s')
    time_constant: float = param_field(0.05, 's', 0.0, 10.0, lo_open=True,
                              desc='first-order speed-loop time constant tau',
                              source='choice: typical servo velocity loop')


@dataclass(frozen=True)
class Initial(_Section):
    """Initial rotor state (small offset breaks the symmetry)."""

    _name = 'initial'
    x: float = param_field(1.0e-3, 'm', -1.0, 1.0, desc='initial rotor x', source='choice')
    y: float = param_field(0.0, 'm', -1.0, 1.0, desc='initial rotor y', source='choice')


@dataclass(frozen=True)
class Solver(_Section):
    """Fixed-step integrator."""

    _name = 'solver'
    dt: float = param_field(5.0e-4, 's', 0.0, 2.0e-3, lo_open=True,
                   desc='largest RK4 step (stability: |lambda|*dt < 2.8 for every mode)',
                   source='numerics: dry contact mode 1016 rad/s -> 0.51; docs/design.md')


@dataclass(frozen=True)
class Sensors(_Section):
    """Virtual DAQ: accelerometer on the chuck and torque strain gauge."""

    _name = 'sensors'
    rate: float = param_field(1000.0, 'Hz', 1.0, 20000.0, desc='DAQ sample rate',
                     source='choice: lab DAQ default')
    seed: int = param_field(0, '-', 0, 2**63 - 1, desc='noise seed (same seed, same data)',
                   source='choice')
    accel_frame: str = param_field('stator', '-', desc='accelerometer frame',
                          source='docs/design.md, Interface contract',
                          choices=('stator', 'chuck'))
    accel_noise: float = param_field(0.02, 'm/s^2', 0.0, desc='accelerometer white-noise std',
                            source='choice: MEMS accelerometer, ~0.6 mg rms at 1 kHz')
    accel_bias: float = param_field(0.0, 'm/s^2', -10.0, 10.0,
                           desc='accelerometer bias (both axes)', source='choice')
    accel_resolution: float = param_field(0.0, 'm/s^2', 0.0,
                                 desc='accelerometer quantisation step (0: none)',
                                 source='choice')
    torque_noise: float = param_field(1.0e-4, 'N*m', 0.0, desc='strain-gauge torque noise std',
                             source='choice')
    torque_resolution: float = param_field(0.0, 'N*m', 0.0,
                                  desc='torque quantisation step (0: none)', source='choice')


@dataclass(frozen=True)
class Estimator(_Section):
    """The twin's state and parameter estimator (docs/design.md, "Estimation")."""

    _name = 'estimator'
    enabled: bool = param_field(True, 'bool', desc='twin assimilates /rig/accel and /rig/torque '
                                '(false: open-loop prediction from the drive)', source='choice')
    method: str = param_field('ckf', '-', desc='filter: cubature Kalman filter (2n sigma points) '
                              'or extended Kalman filter (forward-difference Jacobians)',
                              source='measured: bench_twin_tracking (the EKF diverges at the '
                              'rub onset)', choices=('ckf', 'ekf'))
    accel_noise: float = param_field(1.0e-5, 'm/s^2/sqrt(Hz)', 0.0, 100.0, lo_open=True,
                                     desc='process noise: white lateral acceleration density '
                                     'out of contact', source='tuned: bench_twin_tracking')
    contact_accel_noise: float = param_field(3.0e-5, 'm/s^2/sqrt(Hz)', 0.0, 100.0,
                                             lo_open=True,
                                             desc='process noise: lateral acceleration density '
                                             'in stator contact (penalty model, least certain)',
                                             source='tuned: bench_twin_tracking')
    torsion_noise: float = param_field(1.0e-3, 'rad/s^2/sqrt(Hz)', 0.0, 1000.0, lo_open=True,
                                       desc='process noise: white torsional acceleration density',
                                       source='tuned: NIS consistency at 50 and 100 rpm')
    unbalance_walk: float = param_field(2.0e-5, 'kg*m/sqrt(s)', 0.0, 1.0,
                                        desc='random walk of m e cos psi and m e sin psi',
                                        source='choice: 1 % of m e in ~3 s')
    damping_walk: float = param_field(2.0e-3, 'N*s/m/sqrt(s)', 0.0, 10.0,
                                      desc='random walk of the mud damping D',
                                      source='choice')
    stiffness_walk: float = param_field(0.02, 'N/m/sqrt(s)', 0.0, 100.0,
                                        desc='random walk of the lateral stiffness k_l',
                                        source='choice')
    estimate_damping: bool = param_field(True, 'bool', desc='augment the mud damping D',
                                         source='choice')
    estimate_stiffness: bool = param_field(True, 'bool', desc='augment the stiffness k_l',
                                           source='choice')
    position_std: float = param_field(0.004, 'm', 0.0, 1.0, lo_open=True,
                                      desc='initial std of x and y (prior: centred rotor)',
                                      source='choice: the cubature points sqrt(n) std = '
                                      '12.6 mm stay inside the 15 mm clearance')
    velocity_std: float = param_field(0.2, 'm/s', 0.0, 100.0, lo_open=True,
                                      desc='initial std of xdot and ydot', source='choice')
    twist_std: float = param_field(0.2, 'rad', 0.0, 10.0, lo_open=True,
                                   desc='initial std of the twist beta - phi', source='choice')
    spin_std: float = param_field(1.0, 'rad/s', 0.0, 100.0, lo_open=True,
                                  desc='initial std of betadot - omega_d', source='choice')
    unbalance_std: float = param_field(1.0e-3, 'kg*m', 0.0, 1.0, lo_open=True,
                                       desc='prior std of m e cos psi and m e sin psi',
                                       source='choice: 30 % of the nominal m e')
    damping_std: float = param_field(0.05, 'N*s/m', 0.0, 100.0, lo_open=True,
                                     desc='prior std of the mud damping D', source='choice')
    stiffness_std: float = param_field(2.0, 'N/m', 0.0, 1000.0, lo_open=True,
                                       desc='prior std of the lateral stiffness k_l',
                                       source='choice')
    gate: float = param_field(30.0, '-', 0.0, lo_open=True,
                              desc='innovation gate: NIS above it rejects the sample',
                              source='chi-square(3) at p = 1e-6')
    nis_window: int = param_field(200, 'samples', 2, 1000000,
                                  desc='samples per NIS consistency window', source='choice')
    divergence_ratio: float = param_field(20.0, '-', 1.0, lo_open=True,
                                          desc='mean NIS/dof of a window that counts as bad',
                                          source='choice')
    divergence_windows: int = param_field(5, '-', 1, 1000,
                                          desc='consecutive bad NIS windows that reset the '
                                          'filter', source='choice')
    measurement_timeout: float = param_field(0.25, 's', 0.0, 10.0,
                                             desc='longest wait for /rig/accel and /rig/torque '
                                             'before predicting without them', source='choice')


SECTIONS: tuple[type, ...] = (Rotor, Unbalance, Stator, Shaft, Contact, Mud, Drive, Initial,
                              Solver, Sensors, Estimator)


@dataclass(frozen=True)
class Config:
    """The whole parameter set. Build it with :func:`load_config` or :meth:`from_mapping`."""

    rotor: Rotor = field(default_factory=Rotor)
    unbalance: Unbalance = field(default_factory=Unbalance)
    stator: Stator = field(default_factory=Stator)
    shaft: Shaft = field(default_factory=Shaft)
    contact: Contact = field(default_factory=Contact)
    mud: Mud = field(default_factory=Mud)
    drive: Drive = field(default_factory=Drive)
    initial: Initial = field(default_factory=Initial)
    solver: Solver = field(default_factory=Solver)
    sensors: Sensors = field(default_factory=Sensors)
    estimator: Estimator = field(default_factory=Estimator)

    def __post_init__(self) -> None:
        radius = self.rotor.diameter / 2
        if self.unbalance.radius >= radius:
            raise ConfigError(
                f'unbalance.radius = {self.unbalance.radius!r} is out of range: allowed range '
                f'[0, {radius:g}) m (must be below the rotor radius rotor.diameter/2)')
        if self.stator.diameter <= self.rotor.diameter:
            raise ConfigError(
                f'stator.diameter = {self.stator.diameter!r} is out of range: allowed range '
                f'({self.rotor.diameter:g}, inf) m (must exceed rotor.diameter)')
        if abs(self.drive.speed) > self.drive.max_speed:
            raise ConfigError(
                f'drive.speed = {self.drive.speed!r} is out of range: allowed range '
                f'[-{self.drive.max_speed:g}, {self.drive.max_speed:g}] rad/s '
                f'(|drive.speed| <= drive.max_speed)')

    @property
    def clearance(self) -> float:
        """Radial clearance delta = (D_s - D_r)/2, in m."""
        return (self.stator.diameter - self.rotor.diameter) / 2

    def to_dict(self) -> dict[str, Any]:
        """Flat ``{'section.key': value}`` mapping of every parameter."""
        return {key: value for key, value, _ in self.items()}

    def items(self) -> Iterator[tuple[str, Any, Mapping[str, Any]]]:
        """Yield ``(key, value, metadata)`` for every parameter."""
        for sec_field in fields(self):
            section = getattr(self, sec_field.name)
            for f in fields(section):
                yield f'{sec_field.name}.{f.name}', getattr(section, f.name), f.metadata

    def replace(self, **flat: Any) -> 'Config':
        """Return a copy with some dotted keys changed (``cfg.replace(**{'drive.speed': 1})``)."""
        return Config.from_mapping({**self.to_dict(), **flat})

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> 'Config':
        """Build from a flat dotted mapping; unknown keys are errors."""
        known = {f'{s._name}.{f.name}' for s in SECTIONS for f in fields(s)}
        for key in values:
            if key not in known:
                close = [k for k in sorted(known) if k.split('.')[-1] == key.split('.')[-1]]
                hint = f' (did you mean {", ".join(close)}?)' if close else ''
                raise ConfigError(f'unknown parameter key {key!r}{hint}')
        kwargs = {}
        for sec in SECTIONS:
            sub = {f.name: values[f'{sec._name}.{f.name}'] for f in fields(sec)
                   if f'{sec._name}.{f.name}' in values}
            kwargs[sec._name] = sec(**sub)
        return cls(**kwargs)


def parameter_specs() -> list[tuple[str, Any, Mapping[str, Any]]]:
    """``(key, default, metadata)`` of every parameter, in declaration order."""
    return list(Config().items())


def flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    """Flatten nested YAML mappings into dotted keys."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        dotted = f'{prefix}{key}'
        if isinstance(value, Mapping):
            out.update(flatten(value, dotted + '.'))
        else:
            out[dotted] = value
    return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML parameter file into a flat dotted mapping.

    Accepts either a plain nested mapping (``rotor: {diameter: 0.16}``) or a ROS 2
    params file (``node_name: {ros__parameters: {...}}``; ``/**`` is the wildcard node).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f'cannot read config file {str(path)!r}: {exc.strerror}') from None
    try:
        tree = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f'config file {str(path)!r} is not valid YAML: {exc}') from None
    if not isinstance(tree, Mapping):
        raise ConfigError(f'config file {str(path)!r} must hold a mapping of parameters')
    ros_params = [v['ros__parameters'] for v in tree.values()
                  if isinstance(v, Mapping) and 'ros__parameters' in v]
    merged: dict[str, Any] = {}
    for block in ros_params or [tree]:
        merged.update(flatten(block))
    return merged


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """Parse ``--set key=value`` strings (values are YAML scalars: 1e-3, true, stator)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if '=' not in item:
            raise ConfigError(f'--set {item!r} is invalid: expected key=value')
        key, raw = item.split('=', 1)
        key = key.strip()
        try:
            value = yaml.safe_load(raw) if raw.strip() else raw
        except yaml.YAMLError:
            value = raw
        out[key] = value
    return out


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
                *, strict_keys: bool = True) -> Config:
    """Defaults, then a YAML file, then ``overrides`` (later wins); validated.

    With ``strict_keys=False`` keys that are not model parameters (e.g. a node's own
    ``publish_rate``) are ignored instead of refused.
    """
    values: dict[str, Any] = {}
    if path is not None:
        values.update(read_config_file(path))
    values.update(overrides or {})
    if not strict_keys:
        known = {k for k, _, _ in parameter_specs()}
        values = {k: v for k, v in values.items() if k in known}
    return Config.from_mapping(values)


def defaults_yaml() -> str:
    """The documented defaults as YAML (this is what ``config/defaults.yaml`` holds)."""
    lines = ['# drill_twin parameter defaults (generated by `drill-twin config --defaults`).',
             '# SI units. Each value: description [unit] range -- source.', '']
    current = None
    for key, value, md in parameter_specs():
        section, name = key.split('.')
        if section != current:
            lines.append(f'{section}:')
            current = section
        shown = yaml.safe_dump(value, default_flow_style=True).strip()
        if shown.endswith('...'):
            shown = shown[:-3].strip()
        lines.append(f'  {name}: {shown}'.ljust(36)
                     + f'# {md["desc"]} [{md["unit"]}] {range_text(md)} -- {md["source"]}')
    return '\n'.join(lines) + '\n'
