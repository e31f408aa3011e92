"""ROS parameters declared from the config contract: descriptors, updates, files, refusals."""
from __future__ import annotations

import math

import pytest

from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import DescribeParameters, SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from drill_twin.config import parameter_specs  # noqa: E402
from drill_twin.errors import ConfigError  # noqa: E402
from drill_twin.model.physics import P_MUD, P_PRESCRIBED  # noqa: E402
from drill_twin.nodes.recorder import RecorderNode  # noqa: E402
from drill_twin.nodes.replay import ReplayNode  # noqa: E402
from drill_twin.nodes.rig import RigNode  # noqa: E402
from drill_twin.nodes.sensors import AccelerometerNode  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode  # noqa: E402


def double(name: str, value: float) -> ParameterMsg:
    return ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                        double_value=value))


def set_remote(lab, node_name: str, *params: ParameterMsg):
    probe = lab.probe(f'param_probe_{len(lab.nodes)}')
    client = probe.create_client(SetParameters, f'/{node_name}/set_parameters')
    return lab.call(client, SetParameters.Request(parameters=list(params))).results


@pytest.mark.parametrize('key, value, expected', [
    ('mud.velocity_ratio', 1.5, ['mud.velocity_ratio', '1.5', '1.0']),   # descriptor range
    ('rotor.mass', 0.0, ['rotor.mass', '0.0', '(0, inf)']),             # open bound
    ('unbalance.radius', 0.09, ['unbalance.radius', '0.09', '[0, 0.08)']),  # cross-field
    ('solver.dt', -1e-4, ['solver.dt', '-0.0001', '0.002']),
])
def test_rig_rejects_out_of_range_updates_through_the_service(lab, key, value, expected):
    rig = lab.add(RigNode)
    before = rig.get_parameter(key).value
    (result,) = set_remote(lab, 'rig', double(key, value))
    assert not result.successful
    for text in expected:
        assert text in result.reason, result.reason
    assert rig.get_parameter(key).value == before
    assert rig.params[key] == before


def test_drive_limit_update_outside_its_range_is_rejected(lab):
    drive = lab.add(ServoDriveNode)
    (result,) = set_remote(lab, 'servo_drive', double('drive.max_speed', 500.0))
    assert not result.successful and 'drive.max_speed' in result.reason
    assert '500' in result.reason and '100' in result.reason
    (result,) = set_remote(lab, 'servo_drive', double('drive.max_acceleration', 0.0))
    assert not result.successful and 'drive.max_acceleration' in result.reason
    assert drive.controller.max_acceleration == 10.0
    # a valid one is applied to the controller
    (result,) = set_remote(lab, 'servo_drive', double('drive.max_speed', 12.0))
    assert result.successful
    assert drive.controller.max_speed == 12.0
    # read-only after start-up
    (result,) = set_remote(lab, 'servo_drive', double('publish_rate', 50.0))
    assert not result.successful and 'read-only' in result.reason


def test_accepted_update_reaches_the_model(lab):
    rig = lab.add(RigNode)
    assert rig.model.params[P_MUD] == 1.0
    (result,) = rig.set_parameters([Parameter('mud.enabled', value=False)])
    assert result.successful
    assert rig.model.params[P_MUD] == 0.0 and rig.model.params[P_PRESCRIBED] == 1.0
    (result,) = rig.set_parameters([Parameter('solver.dt', value=1e-4)])
    assert result.successful and rig.model.nsub == 10
    (result,) = rig.set_parameters([Parameter('sensors.rate', value=2000.0)])
    assert not result.successful                  # read-only: the sample grid is fixed


def test_every_config_key_is_declared_with_a_descriptor(lab):
    rig = lab.add(RigNode)
    specs = parameter_specs()
    names = [k for k, _, _ in specs]
    descs = rig.describe_parameters(names)
    for (key, default, md), d in zip(specs, descs):
        assert md['unit'] in d.description and md['desc'] in d.description, key
        if isinstance(default, float):
            (fpr,) = d.floating_point_range
            assert (fpr.from_value, fpr.to_value) == (md['lo'], md['hi'])
    # over the wire as well
    probe = lab.probe()
    client = probe.create_client(DescribeParameters, '/rig/describe_parameters')
    (d,) = lab.call(client, DescribeParameters.Request(names=['mud.velocity_ratio'])).descriptors
    assert d.floating_point_range[0].to_value == 1.0 and '[0, 1]' in d.description


def test_params_file_and_integer_values_for_doubles(lab, tmp_path):
    path = tmp_path / 'rig.yaml'
    path.write_text('/**:\n  ros__parameters:\n    mud:\n      damping: 0.25\n'
                    '    shaft:\n      torsional_stiffness: 2\n'
                    '    sensors:\n      accel_frame: chuck\n')
    rig = lab.add(RigNode, cli_args=['--ros-args', '--params-file', str(path)])
    assert rig.params['mud.damping'] == 0.25
    assert rig.params['shaft.torsional_stiffness'] == 2.0
    assert rig.cfg.shaft.torsional_stiffness == 2.0
    acc = lab.add(AccelerometerNode, cli_args=['--ros-args', '--params-file', str(path)])
    assert acc.cfg.sensors.accel_frame == 'chuck'


def test_bad_start_up_values_are_refused_naming_key_value_and_range(lab):
    with pytest.raises(ConfigError, match=r'unbalance\.radius = 0\.09 .*\[0, 0\.08\)'):
        lab.add(RigNode, params={'unbalance.radius': 0.09})
    with pytest.raises(ConfigError, match=r'mud\.velocity_ratio = 2\.0 .*\[0, 1\]'):
        lab.add(RigNode, params={'mud.velocity_ratio': 2.0})
    with pytest.raises(ConfigError, match='sensors.accel_frame'):
        lab.add(AccelerometerNode, params={'sensors.accel_frame': 'rotor'})


def test_string_choice_and_nan_are_refused_at_run_time(lab):
    acc = lab.add(AccelerometerNode)
    (r,) = acc.set_parameters([Parameter('sensors.accel_frame', value='rotor')])
    assert not r.successful and "'stator', 'chuck'" in r.reason
    (r,) = acc.set_parameters([Parameter('sensors.accel_noise', value=math.nan)])
    assert not r.successful and 'sensors.accel_noise' in r.reason and 'nan' in r.reason
    (r,) = acc.set_parameters([Parameter('sensors.accel_frame', value='chuck')])
    assert r.successful and acc.sensor.frame == 'chuck'


def test_refusals_come_from_rclpy_callbacks_not_a_patched_node(lab):
    rig = lab.add(RigNode)
    assert not {'set_parameters', 'set_parameters_atomically'} & set(vars(rig))
    (r,) = set_remote(lab, 'rig', ParameterMsg(name='rotor.mass', value=ParameterValue(
        type=ParameterType.PARAMETER_INTEGER, integer_value=2)))
    assert not r.successful and 'rotor.mass = 2' in r.reason and 'decimal point' in r.reason
    (r,) = set_remote(lab, 'rig', double('rotor.masss', 2.0))
    assert not r.successful and 'rotor.masss' in r.reason


def test_recorder_and_replay_parameters_are_declared_from_metadata(lab, tmp_path):
    out = str(tmp_path / 'x.mcap')
    with pytest.raises(ConfigError, match=r'queue_depth = 0 .*\[1, 1e\+06\]'):
        lab.add(RecorderNode, params={'output': out, 'queue_depth': 0})
    with pytest.raises(ConfigError, match=r'rate = 2000\.0 .*\(0, 1000\]'):
        lab.add(ReplayNode, params={'file': out, 'rate': 2000.0})
    with pytest.raises(ConfigError, match=r"timing = 'wall'"):
        lab.add(ReplayNode, params={'file': out, 'timing': 'wall'})
    rec = lab.add(RecorderNode, params={'output': out, 'flush_interval': 2})
    assert rec.params['flush_interval'] == 2.0
    (d,) = rec.describe_parameters(['flush_interval'])
    assert d.read_only and d.floating_point_range[0].from_value == 0.01
    assert '[s]' in d.description
    (r,) = rec.set_parameters([Parameter('compression', value='lz4')])
    assert not r.successful and 'compression' in r.reason
