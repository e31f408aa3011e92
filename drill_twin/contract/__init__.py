"""The public interface contract (``docs/design.md``) as one table, :data:`CONTRACT`.

Per topic: message type, meaning, frame and the column map (message field -> named column,
SI unit, and the model output that feeds it). Writers encode from it and readers name their
columns from it. Field paths are dotted (``linear_acceleration.x``); a JointState field is
indexed by joint name (``position[rotor_x]``). Units, time, QoS and the ``/rig/samples``
block are in the submodules ``units``, ``stamps``, ``qos`` and ``samples``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

ROTOR_JOINTS: tuple[str, str, str] = ('rotor_x', 'rotor_y', 'rotor_twist')
DRIVE_JOINT = 'top_drive'
#: joints of /twin/innovation: the measured components
INNOVATION_JOINTS: tuple[str, str, str] = ('accel_x', 'accel_y', 'shaft_torque')
STATOR_FRAME = 'stator'
CHUCK_FRAME = 'chuck'
#: frame of the strain gauge (/rig/torque)
SHAFT_FRAME = 'shaft'

# An Imu field that is not measured: covariance[0] = -1 (sensor_msgs/Imu convention).
UNUSED_COVARIANCE = (-1.0,) + (0.0,) * 8
# The accelerometer is two-axis (x-y); z is reported as 0 with this variance, in
# (m/s^2)^2, so that anything fusing /rig/accel treats z as unmeasured.
UNMEASURED_AXIS_VARIANCE = 1.0e9


def accel_covariance(variance: float) -> tuple[float, ...]:
    """Row-major 3x3 linear_acceleration_covariance of a two-axis accelerometer.

    Parameters
    ----------
    variance : float
        Variance of the x and y readings, (m/s^2)^2 (0 for a noise-free prediction).
    """
    return (variance, 0.0, 0.0, 0.0, variance, 0.0, 0.0, 0.0, UNMEASURED_AXIS_VARIANCE)


@dataclass(frozen=True)
class Column:
    """One message field as a named column: ``field`` path, column ``name``, SI ``unit``.

    ``source`` names the model output that feeds the column when the model writes the
    topic (None: a sensor reading, a command, or a field the writers leave at 0).
    """

    field: str
    name: str
    unit: str
    source: Optional[str] = None


@dataclass(frozen=True)
class Topic:
    """One contract topic. ``frame`` is ``header.frame_id`` (None: no header)."""

    name: str
    type: str
    meaning: str
    frame: Optional[str]
    columns: tuple[Column, ...]
    joints: tuple[str, ...] = ()

    @property
    def column_names(self) -> tuple[str, ...]:
        """Column names in table order."""
        return tuple(c.name for c in self.columns)

    def column(self, name: str) -> Column:
        """The column called ``name`` (KeyError if the topic has none)."""
        for c in self.columns:
            if c.name == name:
                return c
        raise KeyError(f'{self.name} has no column {name!r} (columns: {self.column_names})')


def _imu() -> tuple[Column, ...]:
    return tuple(Column(f'linear_acceleration.{a}', f'a{a}', 'm/s^2') for a in 'xyz')


def _wrench(**sources: str) -> tuple[Column, ...]:
    """Force (N) and torque (N*m) columns fx .. tz; ``sources`` maps column -> output."""
    return tuple(Column(f'wrench.{part}.{a}', f'{part[0]}{a}', unit, sources.get(f'{part[0]}{a}'))
                 for part, unit in (('force', 'N'), ('torque', 'N*m')) for a in 'xyz')


def _joints(joints: tuple[str, ...], *spec: tuple[str, str, str]) -> tuple[Column, ...]:
    """JointState columns: ``spec`` rows (name, unit, source) per field, then per joint."""
    fields = ('position', 'velocity', 'effort')
    per = len(joints)
    return tuple(Column(f'{fields[k // per]}[{joints[k % per]}]', *row)
                 for k, row in enumerate(spec))


_ROTOR = _joints(ROTOR_JOINTS, ('x', 'm', 'x'), ('y', 'm', 'y'), ('twist', 'rad', 'twist'),
                 ('xd', 'm/s', 'xdot'), ('yd', 'm/s', 'ydot'),
                 ('twist_rate', 'rad/s', 'twist_rate'), ('contact_fx', 'N', 'contact_fx'),
                 ('contact_fy', 'N', 'contact_fy'), ('shaft_torque', 'N*m', 'shaft_torque'))
_IMU, _JS, _WRENCH = ('sensor_msgs/msg/Imu', 'sensor_msgs/msg/JointState',
                      'geometry_msgs/msg/WrenchStamped')

#: every recorded contract topic (DAQ topics at the DAQ rate, stamp = sample time)
CONTRACT: dict[str, Topic] = {t.name: t for t in (
    Topic('/drive/command', 'std_msgs/msg/Float64', 'target drive speed', None,
          (Column('data', 'command', 'rad/s'),)),
    Topic('/drive/state', _JS, 'motor angle, speed and reaction torque (100 Hz)', '',
          _joints((DRIVE_JOINT,), ('phi', 'rad', 'phi'), ('omega', 'rad/s', 'omega_d'),
                  ('effort', 'N*m', 'shaft_torque')), (DRIVE_JOINT,)),
    Topic('/rig/accel', _IMU, 'two-axis chuck accelerometer (frame: sensors.accel_frame)',
          STATOR_FRAME, _imu()),
    Topic('/rig/torque', _WRENCH, 'shaft strain gauge: torque.z, other fields 0',
          SHAFT_FRAME, _wrench()),
    Topic('/rig/truth', _JS, 'rotor motion (ground truth); effort: contact force x, y and '
          'shaft torque', STATOR_FRAME, _ROTOR, ROTOR_JOINTS),
    Topic('/twin/state', _JS, 'prediction of /rig/truth by the twin', STATOR_FRAME, _ROTOR,
          ROTOR_JOINTS),
    Topic('/twin/accel', _IMU, 'noise-free prediction of /rig/accel', STATOR_FRAME, _imu()),
    Topic('/twin/mud_force', _WRENCH, 'Muszynska mud force: force.x, force.y',
          STATOR_FRAME, _wrench(fx='mud_fx', fy='mud_fy')),
    Topic('/twin/contact_force', _WRENCH, 'stator contact force; torque.z = friction '
          'torque on the rotor', STATOR_FRAME,
          _wrench(fx='contact_fx', fy='contact_fy', tz='contact_torque')),
    Topic('/twin/innovation', _JS, 'estimator innovations z - h(x) (position), their std '
          '(velocity), NIS, dof and gated flag (effort); frame: sensors.accel_frame',
          STATOR_FRAME, _joints(INNOVATION_JOINTS, ('nu_ax', 'm/s^2'), ('nu_ay', 'm/s^2'),
                                ('nu_tq', 'N*m'), ('std_ax', 'm/s^2'), ('std_ay', 'm/s^2'),
                                ('std_tq', 'N*m'), ('nis', '-'), ('dof', '-'), ('gated', '-')),
          INNOVATION_JOINTS),
)}

#: the rig's internal sample bus (layout: ``contract.samples``; not one of the TOPICS readers load)
SAMPLES_TOPIC = Topic('/rig/samples', 'std_msgs/msg/Float64MultiArray',
                      'one block of model outputs per rig tick', None, ())

#: Extra measured DAQ channels (``drill-twin import``): one topic per channel,
#: ``/daq/<name>`` (std_msgs/Float64, no header: log time = sample time), ``data`` in SI when
#: a unit is known, else as in the file. Outside TOPICS: analysis lists them, replay plays them.
DAQ_PREFIX = '/daq/'
DAQ_TOPIC = Topic(DAQ_PREFIX + '<name>', 'std_msgs/msg/Float64', 'extra DAQ channel', None,
                  (Column('data', 'value', '-'),))

#: topic -> ROS 2 message type
TOPICS: dict[str, str] = {name: t.type for name, t in CONTRACT.items()}

#: joint -> (position, velocity, effort) column names
JOINT_COLUMNS: dict[str, tuple[str, ...]] = {
    joint: tuple(c.name for c in t.columns if c.field.endswith(f'[{joint}]'))
    for t in CONTRACT.values() for joint in t.joints}
