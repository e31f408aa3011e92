"""ROS parameters declared from the configuration contract (:mod:`drill_twin.config`).

:class:`NodeParameters` declares a node's parameters -- config sections plus node-specific
ones, all described by :func:`drill_twin.config.param_metadata` -- with descriptors (unit,
range, allowed strings, read-only), checks values with rclpy, the config dataclasses
(cross-field rules included) and a node-level ``check``, and refuses a bad
``set_parameters`` with a reason naming the key, the value and the allowed range (also
where rclpy's own refusal would not name the key). With ``lock_time_source`` a running
node refuses to switch ``use_sim_time``.
"""
from __future__ import annotations

from dataclasses import fields
import math
from typing import Any, Callable, Iterable, Mapping

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import ParameterNotDeclaredException, ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from drill_twin.config import Config, check_value, parameter_specs, range_text
from drill_twin.errors import ConfigError

T = Parameter.Type
#: how a refusal names the type a parameter wants
TYPE_WORDS = {T.BOOL: 'a boolean (true/false)', T.INTEGER: 'an integer',
              T.DOUBLE: 'a floating-point number', T.STRING: 'a string',
              T.BYTE_ARRAY: 'a byte array', T.BOOL_ARRAY: 'a list of booleans',
              T.INTEGER_ARRAY: 'a list of integers',
              T.DOUBLE_ARRAY: 'a list of floating-point numbers',
              T.STRING_ARRAY: 'a list of strings'}
#: the config sections, by name -> section dataclass
SECTION_TYPES = {f.name: f.default_factory for f in fields(Config)}


def descriptor(key: str, default: Any, md: Mapping[str, Any],
               read_only: bool = False) -> ParameterDescriptor:
    """ParameterDescriptor for one key: description (unit, range), range, read-only."""
    unit = md.get('unit', '')
    if isinstance(default, bool):
        rng = 'true or false'
    elif isinstance(default, (list, str)) and not md.get('choices'):
        rng = 'any'
    else:
        rng = range_text(md)
    text = f'{md["desc"]} [{unit}], allowed {rng}'
    if md.get('source'):
        text += f' -- {md["source"]}'
    d = ParameterDescriptor(name=key, description=text, read_only=bool(read_only))
    if isinstance(default, (bool, list)):
        return d
    if isinstance(default, str):
        if md.get('choices'):
            d.additional_constraints = 'one of: ' + ', '.join(md['choices'])
    elif isinstance(default, int):
        lo = int(md['lo']) if math.isfinite(md['lo']) else -2**63
        hi = int(md['hi']) if math.isfinite(md['hi']) else 2**63 - 1
        d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
    else:
        d.floating_point_range = [FloatingPointRange(from_value=float(md['lo']),
                                                     to_value=float(md['hi']), step=0.0)]
        if md.get('lo_open') or md.get('hi_open'):
            d.additional_constraints = f'open bound(s): {rng}'
    return d


def check_parameter(key: str, value: Any, md: Mapping[str, Any], default: Any) -> Any:
    """:func:`drill_twin.config.check_value`, plus free strings and string lists.

    A ``str`` default without ``choices`` takes any string; a ``list`` default is a string
    array (None, an unset array, reads as ``[]``). Raises ConfigError naming the key.
    """
    if isinstance(default, list):
        value = [] if value is None else value
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f'{key} = {value!r} is invalid: expected a list of strings')
        return list(value)
    if isinstance(default, str) and not md.get('choices'):
        if not isinstance(value, str):
            raise ConfigError(f'{key} = {value!r} is invalid: expected a string')
        return value
    return check_value(key, value, md, default)


def rclpy_overrides(node: Node) -> dict[str, Parameter]:
    """The node's start-up overrides (``-p``, ``--params-file``, ``parameter_overrides``).

    rclpy's own mapping (it has no public accessor): ``declare_parameters`` reads it as it
    is, so the contract coerces a YAML integer for a double and names an out-of-range key
    here first.
    """
    return node._parameter_overrides  # noqa: SLF001 - see the docstring


class NodeParameters:
    """Declare and guard a node's parameters; keeps the validated values.

    Parameters
    ----------
    node : rclpy.node.Node
    sections : iterable of str, optional
        Config sections to declare (``'drive'``, ``'sensors'``, ...); None = all of them.
        When every section is declared the whole :class:`Config` is validated
        (cross-field rules included); otherwise each section on its own.
    keys : iterable of str, optional
        Restrict to these dotted config keys (e.g. only the drive limits).
    extras : mapping, optional
        Node-specific ``name -> (default, param_metadata(...))``; a ``list`` default is a
        string array, a ``str`` default without ``choices`` any string.
    read_only : iterable of str
        Config keys that cannot change after start-up (they need a restart).
    on_change : callable, optional
        Called with ``{key: new value}`` after an accepted update.
    check : callable, optional
        Node-level rule: called with the full proposed ``{key: value}`` mapping (start-up
        and every update); returns None or the refusal reason (naming the key).
    lock_time_source : bool
        Refuse run-time changes of ``use_sim_time``.
    """

    def __init__(self, node: Node, sections: Iterable[str] | None = None,
                 keys: Iterable[str] | None = None,
                 extras: Mapping[str, tuple[Any, Mapping[str, Any]]] | None = None,
                 read_only: Iterable[str] = (),
                 on_change: Callable[[dict[str, Any]], None] | None = None,
                 check: Callable[[Mapping[str, Any]], str | None] | None = None,
                 lock_time_source: bool = False):
        self._node = node
        self._check = check
        self._lock_time_source = bool(lock_time_source)
        self._sections = tuple(sections) if sections is not None else tuple(SECTION_TYPES)
        self._full = set(self._sections) == set(SECTION_TYPES) and keys is None
        wanted = set(keys) if keys is not None else None
        self._specs: dict[str, tuple[Any, Mapping[str, Any]]] = {}
        for key, default, md in parameter_specs():
            if key.split('.')[0] in self._sections and (wanted is None or key in wanted):
                self._specs[key] = (default, md)
        self._config_keys = set(self._specs)
        self._specs.update(extras or {})
        ro = set(read_only) | {k for k, (_, md) in (extras or {}).items()
                               if md.get('read_only')}
        self._coerce_overrides()
        declared = node.declare_parameters('', [
            # an empty list default is declared by type: rclpy would type it BYTE_ARRAY
            (key, T.STRING_ARRAY if default == [] else default,
             descriptor(key, default, md, key in ro))
            for key, (default, md) in self._specs.items()])
        self.values: dict[str, Any] = {p.name: p.value for p in declared}
        message = self.validate(self.values)
        if message:
            raise ConfigError(message)
        self.values = self._normalised(self.values)
        self._on_change = on_change
        self._refusal: tuple[list[Parameter], str] | None = None
        node.add_pre_set_parameters_callback(self._pre_set)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def __getitem__(self, key: str) -> Any:
        return self.values[key]

    def config(self) -> Config:
        """The validated :class:`Config` (undeclared keys at their defaults)."""
        return Config.from_mapping({k: self.values[k] for k in self._config_keys}) \
            if self._full else _partial_config(self._sections, self.values,
                                               self._config_keys)

    def validate(self, values: Mapping[str, Any]) -> str | None:
        """None if ``values`` (all keys) are acceptable, else the reason."""
        try:
            for key, (default, md) in self._specs.items():
                if key not in self._config_keys:
                    check_parameter(key, values[key], md, default)
            cfg_values = {k: values[k] for k in self._config_keys}
            if self._full:
                Config.from_mapping(cfg_values)
            else:
                _partial_config(self._sections, cfg_values, self._config_keys)
        except ConfigError as exc:
            return str(exc)
        if self._check is not None:
            return self._check(self._normalised(values))
        return None

    def _normalised(self, values: Mapping[str, Any]) -> dict[str, Any]:
        return {k: check_parameter(k, v, self._specs[k][1], self._specs[k][0])
                for k, v in values.items()}

    def _pre_set(self, params: list[Parameter]) -> list[Parameter]:
        """Refuse, naming the key, what rclpy would refuse without naming it.

        An undeclared key raises ParameterNotDeclaredException with its name; a wrong type
        or an unset becomes the current value, and :meth:`_on_set` refuses it with the
        reason kept here.
        """
        self._refusal = None
        if not all(isinstance(p, Parameter) for p in params):
            return list(params)  # rclpy raises its TypeError
        missing = [p.name for p in params if not self._node.has_parameter(p.name)]
        if missing:
            raise ParameterNotDeclaredException(missing)
        out, stand_ins, reasons = [], [], []
        for p in params:
            reason = self._precheck(p)
            if reason:
                try:
                    held = self._node.get_parameter(p.name)
                except ParameterUninitializedException:  # an unset array declared by type
                    held = Parameter(p.name, T(self._node.describe_parameter(p.name).type), [])
                p = Parameter(p.name, held.type_, held.value)
                stand_ins.append(p)
                reasons.append(reason)
            out.append(p)
        if reasons:
            self._refusal = (stand_ins, reasons[0])
        return out

    def _precheck(self, p: Parameter) -> str | None:
        """Type / unset / time-source refusal of one declared parameter (or None)."""
        node = self._node
        if p.name == 'use_sim_time' and self._lock_time_source:
            current = node.get_parameter(p.name).value
            if p.type_ != T.BOOL or p.value != current:
                return (f'use_sim_time = {p.value!r} refused: the time source of a running '
                        f'{node.get_name()} cannot change (it is {current}); restart the '
                        'node with -p use_sim_time:=true|false')
            return None
        d = node.describe_parameter(p.name)
        if d.read_only or d.dynamic_typing:
            return None  # rclpy's read-only refusal names the key
        want = T(d.type)
        what = TYPE_WORDS.get(want, want.name)
        unit = self._specs[p.name][1].get('unit', '') if p.name in self._specs else ''
        if want == T.DOUBLE and unit not in ('', '-'):
            what += f' in {unit}'
        if p.type_ == T.NOT_SET:
            return (f'{p.name} cannot be unset (parameter type NOT_SET): it is a '
                    f'fixed-type parameter; send {what}')
        if p.type_ != want:
            hint = ' (write it with a decimal point, e.g. 5.0)' \
                if want == T.DOUBLE and p.type_ == T.INTEGER else ''
            return (f'{p.name} = {p.value!r} is invalid: expected {what}, got a '
                    f'parameter of type {p.type_.name}{hint}')
        return None

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        refusal, self._refusal = self._refusal, None
        if refusal is not None and any(p is q for p in params for q in refusal[0]):
            reason = refusal[1]
        else:
            proposed = dict(self.values)
            proposed.update({p.name: p.value for p in params if p.name in self._specs})
            reason = self.validate(proposed)
        if reason:
            self._node.get_logger().warning(f'parameter update rejected: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _post_set(self, params: list[Parameter]) -> None:
        changed = {p.name: p.value for p in params
                   if p.name in self._specs and _differs(p.value, self.values.get(p.name))}
        if not changed:
            return
        self.values.update(self._normalised(changed))
        if self._on_change is not None:
            try:
                self._on_change({k: self.values[k] for k in changed})
            except Exception as exc:  # noqa: BLE001 - a bad update must not kill the node
                self._node.get_logger().error(f'applying {sorted(changed)} failed: {exc}')

    def _coerce_overrides(self) -> None:
        """Check start-up overrides (ConfigError); let ``key: 2`` set a double."""
        overrides = rclpy_overrides(self._node)
        for key, (default, md) in self._specs.items():
            p = overrides.get(key)
            if p is None:
                continue
            if isinstance(default, float) and p.type_ == T.INTEGER:
                overrides[key] = p = Parameter(key, T.DOUBLE, float(p.value))
            check_parameter(key, p.value, md, default)


def _differs(a: Any, b: Any) -> bool:
    """Not the same value -- -0.0 and 0.0 differ too (the node must hold what was sent)."""
    if isinstance(a, float) and isinstance(b, float):
        return a != b or math.copysign(1.0, a) != math.copysign(1.0, b)
    return type(a) is not type(b) or a != b


def _partial_config(sections: Iterable[str], values: Mapping[str, Any],
                    keys: set[str]) -> 'ConfigView':
    """Validate only the declared sections (no cross-section rule can apply)."""
    kwargs = {}
    for name, section in SECTION_TYPES.items():
        if name in sections:
            kwargs[name] = section(**{f.name: values[f'{name}.{f.name}']
                                      for f in fields(section) if f'{name}.{f.name}' in keys})
    return ConfigView(**kwargs)


class ConfigView:
    """Attribute access to the validated sections of a partial parameter set."""

    def __init__(self, **sections: Any):
        defaults = Config()
        for name in SECTION_TYPES:
            setattr(self, name, sections.get(name, getattr(defaults, name)))
