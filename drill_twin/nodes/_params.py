"""ROS parameters declared from the configuration contract (``core/config.py``).

:class:`NodeParameters` declares a node's parameters -- any set of config sections plus
node-specific extras -- with a ``ParameterDescriptor`` built from the same metadata that
validates the YAML files (description with unit and range, ``FloatingPointRange`` /
``IntegerRange`` from lo/hi, allowed values for strings, read-only where a change needs a
restart). ``--ros-args -p key:=value`` and ``--params-file`` work as for any node. Values
are checked twice: by rclpy against the descriptor range, then by the config dataclasses
(open bounds, cross-field rules such as ``unbalance.radius < rotor.diameter/2``). A
rejected ``set_parameters`` returns ``successful=False`` and a reason naming the key, the
value and the allowed range; the node keeps its old values.

Every refusal names the key. rclpy's own reasons do not always do so ("Wrong parameter
type, expected 'Type.DOUBLE' got 'Type.INTEGER'", "Static parameter cannot be undeclared",
and, through a generator consumed twice in ``Node._check_undeclared_parameters``,
"Invalid access to undeclared parameter(s): []"), so :class:`NodeParameters` puts a
checking front on the node's ``set_parameters`` / ``set_parameters_atomically`` (the
methods the ``~/set_parameters`` and ``~/set_parameters_atomically`` services call): a
wrong ROS type or an attempt to unset (type NOT_SET) a declared key is refused in the
contract's words, an undeclared key is reported by name, and any other refusal that does
not mention its key gets the key put in front. With ``lock_time_source`` a running node
refuses to switch ``use_sim_time`` (its sample grid, stamps and control loop are tied to
one time base; restart it with ``-p use_sim_time:=true`` instead). Node-level rules that
the config contract cannot know (a real-time budget, ...) come in through ``check``.
"""
from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Callable, Iterable, Mapping

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.node import Node
from rclpy.parameter import Parameter

from drill_twin.config import SECTIONS, Config, check_value, parameter_specs, range_text
from drill_twin.errors import ConfigError

INF = math.inf


def extra(default: Any, unit: str, lo: float = -INF, hi: float = INF, *, desc: str,
          lo_open: bool = False, hi_open: bool = False, choices: tuple | None = None,
          read_only: bool = False) -> tuple[Any, dict]:
    """A node-specific parameter in the same (default, metadata) form as the config keys."""
    return default, dict(unit=unit, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                         desc=desc, choices=choices, read_only=read_only)


def descriptor(key: str, default: Any, md: Mapping[str, Any],
               read_only: bool = False) -> ParameterDescriptor:
    """ParameterDescriptor for one key: description (unit, range), range, read-only."""
    unit = md.get('unit', '')
    rng = range_text(md) if not isinstance(default, bool) else 'true or false'
    text = f'{md["desc"]} [{unit}], allowed {rng}'
    if md.get('source'):
        text += f' -- {md["source"]}'
    d = ParameterDescriptor(name=key, description=text, read_only=bool(read_only))
    if isinstance(default, bool):
        return d
    if isinstance(default, str):
        d.additional_constraints = 'one of: ' + ', '.join(md.get('choices') or ())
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
        Node-specific ``name -> extra(...)`` parameters.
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
                 extras: Mapping[str, tuple[Any, dict]] | None = None,
                 read_only: Iterable[str] = (),
                 on_change: Callable[[dict[str, Any]], None] | None = None,
                 check: Callable[[Mapping[str, Any]], str | None] | None = None,
                 lock_time_source: bool = False):
        self._node = node
        self._check = check
        self._lock_time_source = bool(lock_time_source)
        all_sections = tuple(s._name for s in SECTIONS)
        self._sections = tuple(sections) if sections is not None else all_sections
        self._full = set(self._sections) == set(all_sections) and keys is None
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
            (key, default, descriptor(key, default, md, key in ro))
            for key, (default, md) in self._specs.items()])
        self.values: dict[str, Any] = {p.name: p.value for p in declared}
        message = self.validate(self.values)
        if message:
            raise ConfigError(message)
        self.values = self._normalised(self.values)
        self._on_change = on_change
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)
        # the checking front (module docstring); instance attributes shadow the methods, so
        # the parameter services and local callers both go through it
        self._rcl_set_atomically = node.set_parameters_atomically
        node.set_parameters_atomically = self._set_atomically  # type: ignore[method-assign]
        node.set_parameters = self._set_each  # type: ignore[method-assign]

    # -- access ---------------------------------------------------------------------------
    def __getitem__(self, key: str) -> Any:
        return self.values[key]

    def config(self) -> Config:
        """The validated :class:`Config` (undeclared keys at their defaults)."""
        return Config.from_mapping({k: self.values[k] for k in self._config_keys}) \
            if self._full else _partial_config(self._sections, self.values,
                                               self._config_keys)

    # -- validation -----------------------------------------------------------------------
    def validate(self, values: Mapping[str, Any]) -> str | None:
        """None if ``values`` (all keys) are acceptable, else the reason."""
        try:
            for key, (default, md) in self._specs.items():
                if key not in self._config_keys:
                    check_value(key, values[key], md, default)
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
        return {k: check_value(k, v, self._specs[k][1], self._specs[k][0])
                for k, v in values.items()}

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        proposed = dict(self.values)
        for p in params:
            if p.name in self._specs:
                proposed[p.name] = p.value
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

    # -- the checking front -----------------------------------------------------------------
    def _precheck(self, p: Parameter) -> str | None:
        """Type / unset / time-source refusal of one parameter, naming its key (or None)."""
        node = self._node
        if p.name == 'use_sim_time' and self._lock_time_source and node.has_parameter(p.name):
            current = node.get_parameter(p.name).value
            if p.type_ != Parameter.Type.BOOL or p.value != current:
                return (f'use_sim_time = {p.value!r} refused: the time source of a running '
                        f'{node.get_name()} cannot change (it is {current}); restart the '
                        'node with -p use_sim_time:=true|false')
            return None
        if p.name not in self._specs or node.describe_parameter(p.name).read_only:
            return None  # rclpy's read-only refusal names the key
        default, md = self._specs[p.name]
        want, what = _ros_type(default)
        unit = md.get('unit', '')
        if want == Parameter.Type.DOUBLE and unit not in ('', '-'):
            what += f' in {unit}'
        if p.type_ == Parameter.Type.NOT_SET:
            return (f'{p.name} cannot be unset (parameter type NOT_SET): it is a '
                    f'fixed-type parameter; send {what}')
        if p.type_ != want:
            hint = ' (write it with a decimal point, e.g. 5.0)' \
                if want == Parameter.Type.DOUBLE and p.type_ == Parameter.Type.INTEGER else ''
            return (f'{p.name} = {p.value!r} is invalid: expected {what}, got a '
                    f'parameter of type {p.type_.name}{hint}')
        return None

    def _set_atomically(self, parameter_list: list[Parameter]) -> SetParametersResult:
        """``Node.set_parameters_atomically`` with refusals that name their key."""
        for p in parameter_list:
            if not isinstance(p, Parameter):
                break  # let rclpy raise its TypeError
            reason = self._precheck(p)
            if reason:
                self._node.get_logger().warning(f'parameter update rejected: {reason}')
                return SetParametersResult(successful=False, reason=reason)
        try:
            result = self._rcl_set_atomically(parameter_list)
        except ParameterNotDeclaredException:
            missing = [p.name for p in parameter_list if not self._node.has_parameter(p.name)]
            raise ParameterNotDeclaredException(missing) from None
        names = [p.name for p in parameter_list]
        if not result.successful and not any(n in result.reason for n in names):
            result.reason = f'{", ".join(names)}: {result.reason}'
        return result

    def _set_each(self, parameter_list: list[Parameter]) -> list[SetParametersResult]:
        """``Node.set_parameters``: one atomic set per parameter, through the front."""
        return [self._set_atomically([p]) for p in parameter_list]

    def _coerce_overrides(self) -> None:
        """Check start-up overrides; let ``key: 2`` set a double (YAML ints are common).

        rclpy would refuse the override as INTEGER vs DOUBLE, and word a range error its
        own way; rclpy has no public API for the overrides, hence the private attribute.
        Raises ConfigError naming the key, the value and the allowed range.
        """
        overrides = getattr(self._node, '_parameter_overrides', None)
        if not overrides:
            return
        for key, (default, md) in self._specs.items():
            p = overrides.get(key)
            if p is None:
                continue
            if isinstance(default, float) and p.type_ == Parameter.Type.INTEGER:
                overrides[key] = p = Parameter(key, Parameter.Type.DOUBLE, float(p.value))
            # refuse with the contract's wording (key, value, range) before rclpy does
            check_value(key, p.value, md, default)


def _differs(a: Any, b: Any) -> bool:
    """Not the same value -- -0.0 and 0.0 differ too (the node must hold what was sent)."""
    if isinstance(a, float) and isinstance(b, float):
        return a != b or math.copysign(1.0, a) != math.copysign(1.0, b)
    return type(a) is not type(b) or a != b


def _ros_type(default: Any) -> tuple[Parameter.Type, str]:
    """The ROS parameter type a key's default declares, and how to say it."""
    if isinstance(default, bool):
        return Parameter.Type.BOOL, 'a boolean (true/false)'
    if isinstance(default, int):
        return Parameter.Type.INTEGER, 'an integer'
    if isinstance(default, float):
        return Parameter.Type.DOUBLE, 'a floating-point number'
    return Parameter.Type.STRING, 'a string'


def _partial_config(sections: Iterable[str], values: Mapping[str, Any],
                    keys: set[str]) -> Config:
    """Validate only the declared sections (no cross-section rule can apply)."""
    kwargs = {}
    for sec in SECTIONS:
        if sec._name in sections:
            kwargs[sec._name] = sec(**{f.name: values[f'{sec._name}.{f.name}']
                                       for f in fields(sec) if f'{sec._name}.{f.name}' in keys})
    return _ConfigView(**kwargs)


class _ConfigView:
    """Attribute access to the validated sections of a partial parameter set."""

    def __init__(self, **sections: Any):
        defaults = Config()
        for sec in SECTIONS:
            setattr(self, sec._name, sections.get(sec._name, getattr(defaults, sec._name)))


__all__ = ['NodeParameters', 'descriptor', 'extra']
