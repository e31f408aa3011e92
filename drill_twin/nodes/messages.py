"""Live encoding of the contract: rclpy messages filled from the contract table.

:class:`TopicWriter` publishes one contract topic from blocks of column values: the
message is built once from the type template (:func:`drill_twin.contract.messages.template`)
and only the stamp and the written columns change per sample, so the 1 kHz streams cost
what hand-written assignments cost. ``/rig/samples`` is converted here between
``std_msgs/Float64MultiArray`` and :class:`~drill_twin.model.rotor.Outputs` through
:mod:`drill_twin.contract.samples`.
"""
from __future__ import annotations

import array
import importlib
from typing import Any, Mapping, Optional, Sequence

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from drill_twin.contract import CONTRACT
from drill_twin.contract.messages import field_slots, template
from drill_twin.contract.samples import pack_samples, parse_samples as parse_block, read_columns
from drill_twin.contract.stamps import split_ns_array
from drill_twin.model.rotor import Outputs


def message_class(type_name: str) -> type:
    """``pkg/msg/Type`` -> the generated Python class (ImportError, AttributeError)."""
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def fill(msg: Any, values: Mapping[str, Any]) -> Any:
    """Set the (nested dict) ``values`` on a message object in place; returns ``msg``."""
    for key, value in values.items():
        if isinstance(value, Mapping):
            fill(getattr(msg, key), value)
        else:
            setattr(msg, key, value)
    return msg


class TopicWriter:
    """Publisher of one contract topic, fed with rows of the given ``columns``.

    Parameters
    ----------
    node : rclpy.node.Node
    topic : str
        A contract topic; published under the relative name (``rig/truth``).
    qos : rclpy.qos.QoSProfile
    columns : sequence of str
        Columns of every row, in order; an array field's columns must be adjacent and in
        joint order. Other fields keep their template value.
    frame : str, optional
        ``header.frame_id`` instead of the topic's frame (see :meth:`set_fields`).
    fields
        Constant top-level fields, as for :func:`~drill_twin.contract.messages.template`.
    """

    def __init__(self, node: Any, topic: str, qos: Any, columns: Sequence[str],
                 frame: Optional[str] = None, **fields: Any):
        spec = CONTRACT[topic]
        self.msg = fill(message_class(spec.type)(), template(topic, frame, **fields))
        self.publisher = node.create_publisher(type(self.msg), spec.name.lstrip('/'), qos)
        self._scalars: list[tuple[Any, str, int]] = []
        self._arrays: list[tuple[str, slice]] = []
        for path, idx in field_slots(spec, columns):
            if isinstance(idx, int):
                obj = self.msg
                for key in path[:-1]:
                    obj = getattr(obj, key)
                self._scalars.append((obj, path[-1], idx))
            elif list(idx) == list(range(idx[0], idx[0] + len(idx))):
                self._arrays.append((path[0], slice(idx[0], idx[0] + len(idx))))
            else:
                raise ValueError(f'{topic}: columns of {path[0]} must be adjacent, in '
                                 'joint order')

    def set_fields(self, frame: Optional[str] = None, **fields: Any) -> None:
        """Change the frame or constant fields of the following messages."""
        if frame is not None:
            self.msg.header.frame_id = frame
        fill(self.msg, fields)

    def publish(self, t_ns: np.ndarray, block: Any) -> int:
        """Publish one message per row of ``block`` ((n, k)), stamped ``t_ns``; returns n."""
        secs, nsecs = split_ns_array(t_ns)
        rows = np.asarray(block, dtype=np.float64).tolist()
        msg, publish = self.msg, self.publisher.publish
        stamp, scalars, arrays = msg.header.stamp, self._scalars, self._arrays
        for sec, nsec, row in zip(secs, nsecs, rows):
            stamp.sec = sec
            stamp.nanosec = nsec
            for obj, attr, i in scalars:
                setattr(obj, attr, row[i])
            for attr, sel in arrays:
                setattr(msg, attr, row[sel])
            publish(msg)
        return len(rows)

    def publish_one(self, t_ns: int, row: Sequence[float]) -> None:
        """Publish one message stamped ``t_ns`` with the column values ``row``."""
        self.publish(np.array([t_ns], dtype=np.int64), [row])


def _block(msg: Float64MultiArray) -> tuple[list, int, np.ndarray]:
    data = np.frombuffer(msg.data, dtype=np.float64) if isinstance(msg.data, array.array) \
        else np.asarray(msg.data, dtype=np.float64)
    return ([(d.label, d.size, d.stride) for d in msg.layout.dim], msg.layout.data_offset,
            data)


def samples_message(t_ns: np.ndarray, out: Outputs, msg: Optional[Float64MultiArray] = None
                    ) -> Float64MultiArray:
    """One /rig/samples message (``contract.samples`` layout); reuses ``msg`` if given."""
    flat, dims = pack_samples(t_ns, out.data)
    msg = msg or Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                      for label, size, stride in dims]
    msg.layout.data_offset = 0
    msg.data = array.array('d', flat.tobytes())
    return msg


def parse_samples(msg: Float64MultiArray) -> Outputs:
    """/rig/samples -> :class:`Outputs` (ValueError on an unexpected layout)."""
    return Outputs(*parse_block(*_block(msg)))


def sample_columns(msg: Float64MultiArray, names: Sequence[str]) -> np.ndarray:
    """The ``names`` columns of a /rig/samples block, (n, k) (ValueError as above)."""
    return read_columns(*_block(msg), names)
