"""Offline encoding of contract messages: rows of column values -> message dicts.

The dicts use the ROS 2 field names, as the MCAP writer CDR-encodes them (fields left out
take their defaults). :data:`TEMPLATES` holds each type's constant fields; the live nodes
fill rclpy messages from the same templates (:mod:`drill_twin.nodes.messages`).
"""
from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping, Optional, Sequence

import numpy as np

from drill_twin.contract import (CONTRACT, UNUSED_COVARIANCE, Topic, accel_covariance)
from drill_twin.contract.stamps import stamp_dict

#: constant fields per message type (nested dicts, as the offline messages carry them)
TEMPLATES: dict[str, dict[str, Any]] = {
    'sensor_msgs/msg/Imu': {
        'orientation': {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 1.0},
        'orientation_covariance': list(UNUSED_COVARIANCE),
        'angular_velocity_covariance': list(UNUSED_COVARIANCE),
        'linear_acceleration_covariance': list(accel_covariance(0.0))},
}


def field_path(field: str) -> tuple[tuple[str, ...], Optional[str]]:
    """``'wrench.force.x'`` -> (('wrench', 'force', 'x'), None);
    ``'position[rotor_x]'`` -> (('position',), 'rotor_x')."""
    joint = None
    if field.endswith(']'):
        field, joint = field[:-1].split('[')
    return tuple(field.split('.')), joint


def template(topic: str, frame: Optional[str] = None, **fields: Any) -> dict[str, Any]:
    """The constant part of a ``topic`` message: type template, joint names, frame.

    ``fields`` override top-level template fields (e.g. ``linear_acceleration_covariance``).
    The header stamp is left out (it changes with every message).
    """
    spec = CONTRACT[topic]
    out = dict(TEMPLATES.get(spec.type, {}))
    if spec.joints:
        out['name'] = list(spec.joints)
    if spec.frame is not None:
        out['header'] = {'frame_id': spec.frame if frame is None else frame}
    out.update(fields)
    return out


def field_slots(spec: Topic, columns: Sequence[str]) -> list[tuple[tuple[str, ...], Any]]:
    """(path, row index) per scalar field; (path, [row index per joint]) per array field."""
    scalars, arrays = [], {}
    for i, name in enumerate(columns):
        path, joint = field_path(spec.column(name).field)
        if joint is None:
            scalars.append((path, i))
        else:
            arrays.setdefault(path, [None] * len(spec.joints))[spec.joints.index(joint)] = i
    for path, idx in arrays.items():
        if None in idx:
            missing = [j for j, i in zip(spec.joints, idx) if i is None]
            raise ValueError(f'{spec.name}: {path[0]} needs every joint; missing {missing}')
    return scalars + list(arrays.items())


def _builder(node: dict) -> Callable[[Sequence[float]], dict]:
    """A function row -> nested dict for a tree of {key: row index | [indices] | subtree}."""
    leaves = [(k, v) for k, v in node.items() if isinstance(v, int)]
    lists = [(k, v) for k, v in node.items() if isinstance(v, list)]
    subs = [(k, _builder(v)) for k, v in node.items() if isinstance(v, dict)]

    def build(row: Sequence[float]) -> dict:
        d = {k: row[i] for k, i in leaves}
        for k, idx in lists:
            d[k] = [row[i] for i in idx]
        for k, f in subs:
            d[k] = f(row)
        return d
    return build


def encoder(topic: str, columns: Sequence[str], frame: Optional[str] = None,
            **fields: Any) -> Callable[[int, Sequence[float]], dict]:
    """A function ``(t_ns, row) -> message dict`` for ``topic``.

    Parameters
    ----------
    topic : str
        A :data:`~drill_twin.contract.CONTRACT` topic.
    columns : sequence of str
        The column names each ``row`` carries, in order (other fields stay at their
        template value or default; an array field needs every joint's column).
    frame : str, optional
        ``header.frame_id`` instead of the topic's frame.
    fields
        Top-level constant fields, as for :func:`template`.
    """
    spec = CONTRACT[topic]
    const = template(topic, frame, **fields)
    tree: dict = {}
    for path, idx in field_slots(spec, columns):
        node = tree
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = idx
    build = _builder(tree)
    if spec.frame is None:
        return lambda t_ns, row: {**const, **build(row)}
    frame_id = const.pop('header')['frame_id']

    def encode(t_ns: int, row: Sequence[float]) -> dict:
        msg = {'header': {'stamp': stamp_dict(t_ns), 'frame_id': frame_id}, **const}
        msg.update(build(row))
        return msg
    return encode


def model_columns(topic: str) -> tuple[str, ...]:
    """Names of the ``topic`` columns the model outputs feed (``Column.source`` set)."""
    return tuple(c.name for c in CONTRACT[topic].columns if c.source)


def model_block(topic: str, out: Any, columns: Optional[Iterable[str]] = None) -> np.ndarray:
    """(n, k) float64 block of model outputs for ``columns`` (default :func:`model_columns`).

    ``out`` is any object with the output arrays as attributes
    (:class:`~drill_twin.model.rotor.Outputs`).
    """
    spec = CONTRACT[topic]
    names = model_columns(topic) if columns is None else tuple(columns)
    return np.column_stack([getattr(out, spec.column(n).source) for n in names])


def message_dict(topic: str, t_ns: int, values: Mapping[str, float],
                 frame: Optional[str] = None, **fields: Any) -> dict:
    """One ``topic`` message from ``{column: value}`` (for a stream, use :func:`encoder`)."""
    return encoder(topic, tuple(values), frame, **fields)(t_ns, tuple(values.values()))
