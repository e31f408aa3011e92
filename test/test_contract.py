"""The contract table: every entry names real message fields and round-trips through files."""
import subprocess
import sys

import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from drill_twin.contract import CONTRACT, JOINT_COLUMNS, SAMPLES_TOPIC, TOPICS, msgdefs
from drill_twin.contract.messages import (encoder, field_path, message_dict, model_block,
                                          model_columns)
from drill_twin.contract.qos import QosOffer, offers_from_yaml, offers_to_yaml
from drill_twin.contract.samples import (SAMPLE_COLUMNS, pack_samples, parse_samples,
                                         read_columns)
from drill_twin.contract.units import quantity
from drill_twin.model.physics import OUT_NAMES
from drill_twin.model.rotor import Outputs
from drill_twin.nodes.qos import offer_from_profile, offered_qos_yaml, qos_from_offer
from drill_twin.recording.reader import iter_messages
from drill_twin.recording.writer import McapRecorder


def _field_type(type_name: str, path: tuple[str, ...]) -> msgdefs.FieldDef:
    fields = {f.name: f for f in msgdefs.message_fields(type_name)}
    field = fields[path[0]]
    return field if len(path) == 1 else _field_type(field.type, path[1:])


def _field_value(msg, field: str) -> float:
    """A column's value in a decoded message (JointState fields by joint name)."""
    path, joint = field_path(field)
    value = msg
    for key in path:
        value = getattr(value, key)
    return float(value if joint is None else value[list(msg.name).index(joint)])


@pytest.mark.parametrize('topic', sorted(CONTRACT))
def test_every_column_names_a_float64_field_of_its_type(topic):
    spec = CONTRACT[topic]
    assert spec.name == topic and TOPICS[topic] == spec.type
    assert spec.type in msgdefs.type_names()
    assert len(set(spec.column_names)) == len(spec.columns)
    if spec.frame is not None:
        assert 'header' in {f.name for f in msgdefs.message_fields(spec.type)}
    for col in spec.columns:
        path, joint = field_path(col.field)
        f = _field_type(spec.type, path)
        assert f.type == 'float64', col
        assert f.is_array == (joint is not None), col
        assert joint is None or joint in spec.joints, col
        quantity(col.unit)                                    # an SI unit of a quantity
        assert col.source is None or col.source in OUT_NAMES + ('twist', 'twist_rate')


def test_joint_columns_and_samples_topic():
    assert JOINT_COLUMNS['rotor_x'] == ('x', 'xd', 'contact_fx')
    assert JOINT_COLUMNS['top_drive'] == ('phi', 'omega', 'effort')
    assert SAMPLES_TOPIC.type in msgdefs.type_names() and SAMPLES_TOPIC.name not in TOPICS


def test_every_topic_written_and_read_back_by_its_column_map(tmp_path):
    """Distinct values per column survive encode -> CDR -> decode at the mapped field."""
    path = tmp_path / 'all.mcap'
    sent = {}
    with McapRecorder(path) as rec:
        for k, (topic, spec) in enumerate(sorted(CONTRACT.items())):
            rec.add_channel(topic, spec.type)
            values = {c.name: 10.0 * k + i + 0.5 for i, c in enumerate(spec.columns)}
            sent[topic] = values
            rec.write(topic, message_dict(topic, 1_000_000_123, values), 5)
    got = {topic: msg for topic, _, _, _, msg in iter_messages(path)}
    assert set(got) == set(CONTRACT)
    for topic, values in sent.items():
        spec = CONTRACT[topic]
        assert {n: _field_value(got[topic], spec.column(n).field) for n in values} == values
        if spec.frame is not None:
            h = got[topic].header
            assert (h.stamp.sec, h.stamp.nanosec, h.frame_id) == (1, 123, spec.frame)
        if spec.joints:
            assert list(got[topic].name) == list(spec.joints)


def test_encoder_leaves_unwritten_fields_at_template_or_default():
    imu = encoder('/rig/accel', ('ax', 'ay'), 'chuck')(2_000_000_000, (1.0, 2.0))
    assert imu['header'] == {'stamp': {'sec': 2, 'nanosec': 0}, 'frame_id': 'chuck'}
    assert imu['linear_acceleration'] == {'x': 1.0, 'y': 2.0}
    assert imu['orientation_covariance'][0] == -1.0
    assert imu['linear_acceleration_covariance'][8] == 1e9
    truth = encoder('/rig/truth', ('x', 'y', 'twist'))(0, (1.0, 2.0, 3.0))
    assert truth['position'] == [1.0, 2.0, 3.0] and 'effort' not in truth
    with pytest.raises(ValueError, match='needs every joint'):
        encoder('/rig/truth', ('x', 'y'))
    assert message_dict('/drive/command', 0, {'command': 4.0}) == {'data': 4.0}


def test_model_block_takes_the_mapped_outputs():
    out = Outputs(np.arange(3), np.random.default_rng(1).normal(size=(3, len(OUT_NAMES))))
    block = model_block('/twin/contact_force', out)
    assert model_columns('/twin/contact_force') == ('fx', 'fy', 'tz')
    np.testing.assert_array_equal(block, np.column_stack(
        [out.contact_fx, out.contact_fy, out.contact_torque]))
    np.testing.assert_array_equal(model_block('/rig/truth', out)[:, 2], out.twist)


def test_samples_pack_parse_round_trip_by_label():
    t = np.array([1_545_955_200_000_000_001, 1_545_955_200_001_000_001])
    data = np.random.default_rng(2).normal(size=(2, len(OUT_NAMES)))
    flat, dims = pack_samples(t, data)
    t2, data2 = parse_samples(dims, 0, flat)
    np.testing.assert_array_equal(t2, t)                    # exact ns in float64 columns
    np.testing.assert_array_equal(data2, data)
    # columns found by label, in any order, after a data offset
    order = list(reversed(SAMPLE_COLUMNS))
    block = flat.reshape(2, -1)[:, [SAMPLE_COLUMNS.index(c) for c in order]]
    shuffled = [dims[0], (','.join(order), dims[1][1], dims[1][2])]
    t3, data3 = parse_samples(shuffled, 3, np.concatenate([[9.0] * 3, block.ravel()]))
    np.testing.assert_array_equal(t3, t)
    np.testing.assert_array_equal(data3, data)
    torque = read_columns(dims, 0, flat, ('shaft_torque',))
    np.testing.assert_array_equal(torque[:, 0], data[:, OUT_NAMES.index('shaft_torque')])
    with pytest.raises(ValueError, match='lack'):
        read_columns([dims[0], ('t_sec,t_nsec', 2, 2)], 0, flat[:4])
    with pytest.raises(ValueError):
        parse_samples(dims, 0, flat[:-1])                   # shorter than the layout
    with pytest.raises(ValueError, match='dimensions'):
        parse_samples(dims[:1], 0, flat)


def test_qos_offer_yaml_through_rclpy_profiles():
    offered = QoSProfile(depth=7, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    text = offered_qos_yaml([offered])
    assert offers_from_yaml(text) == [offer_from_profile(offered)]
    assert offers_from_yaml(text)[0].depth == 7
    replayed = qos_from_offer(text, default_depth=100)
    assert (replayed.reliability, replayed.durability, replayed.history, replayed.depth) == (
        ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.TRANSIENT_LOCAL,
        HistoryPolicy.KEEP_LAST, 100)
    keep_all = qos_from_offer(offers_to_yaml([QosOffer(history='keep_all', depth=5000)]))
    assert keep_all.history == HistoryPolicy.KEEP_ALL and keep_all.depth == 5000
    for bad in ('', 'not: [a, sequence', '- reliability: sometimes'):
        fallback = qos_from_offer(bad, default_depth=10)
        assert (fallback.reliability, fallback.depth) == (ReliabilityPolicy.RELIABLE, 10)


def test_contract_package_imports_no_ros():
    code = ('import sys, drill_twin.contract.messages, drill_twin.contract.samples, '
            'drill_twin.contract.qos, drill_twin.contract.stamps; '
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'std_msgs', "
            "'sensor_msgs', 'geometry_msgs', 'builtin_interfaces')]; "
            'assert not bad, bad')
    subprocess.run([sys.executable, '-c', code], check=True)
