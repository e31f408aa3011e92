"""Property-based ROS parameter updates of running nodes (issue "Reliability and safety", 2).

Random keys (every declared parameter, rclpy's own included, plus undeclared ones) and
random values of every ROS parameter type -- doubles with nan/inf and values at and just
beyond the range edges, integers, strings, booleans, arrays, NOT_SET -- go through the
real ``~/set_parameters`` and ``~/set_parameters_atomically`` services of a running twin,
rig and servo drive. Every update is either applied exactly (the ROS parameter and the
value the node works with both hold what was sent) or refused with a reason that names
the key, the node keeping its values; no callback ever raises (the executor would re-raise
it here) and the nodes keep publishing.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType as PT  # noqa: E402
from rcl_interfaces.msg import ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters, SetParametersAtomically  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from drill_twin.config import parameter_specs  # noqa: E402
from drill_twin.model.rotor import substeps  # noqa: E402
from drill_twin.model.physics import pack_params  # noqa: E402
from drill_twin.nodes.model_node import ModelNode  # noqa: E402
from drill_twin.nodes.rig import RigNode  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode  # noqa: E402
from drill_twin.nodes.twin import TwinNode  # noqa: E402

CONFIG_KEYS = {k for k, _, _ in parameter_specs()}
FIELD = {PT.PARAMETER_BOOL: 'bool_value', PT.PARAMETER_INTEGER: 'integer_value',
         PT.PARAMETER_DOUBLE: 'double_value', PT.PARAMETER_STRING: 'string_value',
         PT.PARAMETER_BYTE_ARRAY: 'byte_array_value',
         PT.PARAMETER_BOOL_ARRAY: 'bool_array_value',
         PT.PARAMETER_INTEGER_ARRAY: 'integer_array_value',
         PT.PARAMETER_DOUBLE_ARRAY: 'double_array_value',
         PT.PARAMETER_STRING_ARRAY: 'string_array_value'}
INT64 = st.integers(-2**63, 2**63 - 1)
# NUL cannot travel in a CDR string (it ends it) and the client encodes UTF-8 (no lone
# surrogates): transport facts, not the node's concern
TEXT = st.text(st.characters(codec='utf-8', blacklist_characters='\x00'), max_size=8)
ANY_VALUE = st.one_of(
    st.tuples(st.just(PT.PARAMETER_BOOL), st.booleans()),
    st.tuples(st.just(PT.PARAMETER_INTEGER), INT64),
    st.tuples(st.just(PT.PARAMETER_DOUBLE), st.floats()),
    st.tuples(st.just(PT.PARAMETER_STRING), TEXT),
    st.tuples(st.just(PT.PARAMETER_BYTE_ARRAY),
              st.lists(st.binary(min_size=1, max_size=1), max_size=3)),
    st.tuples(st.just(PT.PARAMETER_BOOL_ARRAY), st.lists(st.booleans(), max_size=3)),
    st.tuples(st.just(PT.PARAMETER_INTEGER_ARRAY), st.lists(INT64, max_size=3)),
    st.tuples(st.just(PT.PARAMETER_DOUBLE_ARRAY), st.lists(st.floats(), max_size=3)),
    st.tuples(st.just(PT.PARAMETER_STRING_ARRAY), st.lists(TEXT, max_size=3)),
    st.just((PT.PARAMETER_NOT_SET, None)),
)
UNDECLARED = st.sampled_from(['drive.speed_limit', 'rotor', 'mud.enable', 'x', 'tick rate'])


def value_msg(kind: int, value) -> ParameterValue:
    pv = ParameterValue(type=kind)
    if kind != PT.PARAMETER_NOT_SET:
        setattr(pv, FIELD[kind], value)
    return pv


def typed_values(descriptor) -> st.SearchStrategy:
    """Values of a key's declared type: inside its range, at its edges and just beyond."""
    kind = descriptor.type
    if kind == PT.PARAMETER_DOUBLE and descriptor.floating_point_range:
        r = descriptor.floating_point_range[0]
        lo, hi = r.from_value, r.to_value
        edges = [e for e in (lo, hi, math.nextafter(lo, -math.inf),
                             math.nextafter(hi, math.inf), lo * (1 + 1e-7), hi * (1 + 1e-7),
                             0.0, -0.0, 5e-324) if math.isfinite(e)]
        inside = st.floats(max(lo, -1e6), min(hi, 1e6))
        return st.tuples(st.just(kind), st.one_of(inside, st.sampled_from(edges),
                                                  st.floats()))
    if kind == PT.PARAMETER_INTEGER and descriptor.integer_range:
        r = descriptor.integer_range[0]
        edges = [v for v in (r.from_value, r.to_value, r.from_value - 1, r.to_value + 1)
                 if -2**63 <= v < 2**63]
        return st.tuples(st.just(kind), st.one_of(st.integers(r.from_value, r.to_value),
                                                  st.sampled_from(edges)))
    if kind == PT.PARAMETER_STRING:
        choices = descriptor.additional_constraints.partition(':')[2].split(',')
        words = [c.strip() for c in choices if c.strip()] + ['', 'STATOR', 'chuck ']
        return st.tuples(st.just(kind), st.one_of(st.sampled_from(words), TEXT))
    if kind == PT.PARAMETER_BOOL:
        return st.tuples(st.just(kind), st.booleans())
    return ANY_VALUE


def edge_values(descriptor) -> list[tuple[int, object]]:
    """The values a sweep of one key sends: its range edges and the classic traps."""
    out = [(PT.PARAMETER_NOT_SET, None), (PT.PARAMETER_STRING, '1.0'),
           (PT.PARAMETER_DOUBLE_ARRAY, [1.0])]
    if descriptor.type == PT.PARAMETER_DOUBLE and descriptor.floating_point_range:
        r = descriptor.floating_point_range[0]
        lo, hi = r.from_value, r.to_value
        inner_lo, inner_hi = max(lo, -1e300), min(hi, 1e300)
        out += [(PT.PARAMETER_DOUBLE, v) for v in (
            lo, hi, math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf),
            lo + 1e-7 * abs(lo), hi - 1e-7 * abs(hi), 0.0, -0.0, 5e-324, 1e-300,
            inner_lo + 0.3 * (inner_hi - inner_lo), math.nan, math.inf, -math.inf)]
        out.append((PT.PARAMETER_INTEGER, 1))
    elif descriptor.type == PT.PARAMETER_INTEGER and descriptor.integer_range:
        r = descriptor.integer_range[0]
        out += [(PT.PARAMETER_INTEGER, v) for v in (r.from_value, r.to_value, r.from_value - 1,
                                                    r.to_value + 1, 0) if -2**63 <= v < 2**63]
        out.append((PT.PARAMETER_DOUBLE, 1.0))
    elif descriptor.type == PT.PARAMETER_BOOL:
        out += [(PT.PARAMETER_BOOL, True), (PT.PARAMETER_BOOL, False),
                (PT.PARAMETER_INTEGER, 1)]
    return out


def same(a, b) -> bool:
    if isinstance(a, (list, tuple, np.ndarray)) or hasattr(a, 'tolist'):
        return list(a) == list(b)
    return type(a) is type(b) and a == b and (
        not isinstance(a, float) or math.copysign(1, a) == math.copysign(1, b))


def internal(node, key: str):
    """The value the node works with for ``key`` (None: nothing beyond the parameter)."""
    if isinstance(node, ServoDriveNode):
        c = node.controller
        worked = {'drive.max_speed': c.max_speed, 'drive.max_acceleration': c.max_acceleration,
                  'drive.time_constant': c.motor.time_constant,
                  'watchdog_timeout': c.watchdog_timeout}
        if key in worked:
            return worked[key]
    elif isinstance(node, ModelNode) and key in CONFIG_KEYS:
        section, name = key.split('.')
        return getattr(getattr(node.cfg, section), name)
    return node.params.values.get(key)


def consistent(node) -> None:
    """The model a rig/twin integrates is the one its parameters describe."""
    if isinstance(node, ModelNode):
        assert node.model.cfg is node.cfg
        assert np.array_equal(node.model.params, pack_params(node.cfg, prescribed=True))
        assert (node.model.nsub, node.model.h) == substeps(node.model.sample_dt,
                                                           node.cfg.solver.dt)
    if isinstance(node, TwinNode):
        rate = node.params['publish_rate'] or node.rate
        assert node.rate / node._every == pytest.approx(rate, rel=1e-6)


def snapshot(node, keys) -> dict:
    return {k: (node.get_parameter(k).value if node.has_parameter(k) else None,
                internal(node, k)) for k in keys}


def check(node, updates: list[tuple[str, ParameterValue]], result, before: dict) -> None:
    keys = [k for k, _ in updates]
    if result.successful:
        for key, pv in updates:
            sent = Parameter.from_parameter_msg(ParameterMsg(name=key, value=pv))
            held = node.get_parameter(key)
            assert held.type_ == sent.type_ and same(held.value, sent.value), (key, sent.value)
            worked = internal(node, key)
            if worked is not None:
                assert same(worked, sent.value), (key, worked, sent.value)
    else:
        assert any(k in result.reason for k in keys), (keys, result.reason)
        assert snapshot(node, keys) == before, (keys, result.reason)
    consistent(node)


def restore(node, before: dict) -> None:
    back = [Parameter(k, value=v) for k, (v, _) in before.items()
            if v is not None and not same(node.get_parameter(k).value, v)]
    if back:
        assert node.set_parameters_atomically(back).successful


@pytest.mark.parametrize('node_cls', [TwinNode, RigNode, ServoDriveNode])
def test_random_updates_are_applied_exactly_or_refused_naming_the_key(lab, node_cls):
    drive = lab.add(ServoDriveNode) if node_cls is not ServoDriveNode else None
    node = lab.add(node_cls)
    name = node.get_name()
    probe = lab.probe('param_fuzzer')
    single = probe.create_client(SetParameters, f'/{name}/set_parameters')
    atomic = probe.create_client(SetParametersAtomically, f'/{name}/set_parameters_atomically')
    out_topic = {'twin': 'twin/state', 'rig': 'rig/truth', 'servo_drive': 'drive/state'}[name]
    received = []
    probe.create_subscription(JointState, out_topic, received.append, 100)
    declared = sorted(node._parameters)
    descriptors = dict(zip(declared, node.describe_parameters(declared)))
    # mostly declared keys with values of their type (so that many updates are valid)
    keys = st.integers(0, 7).flatmap(
        lambda i: UNDECLARED if i == 0 else st.sampled_from(declared))

    def value_for(data, key):
        typed = key in descriptors and data.draw(st.integers(0, 3)) > 0
        kind, value = data.draw(typed_values(descriptors[key]) if typed else ANY_VALUE)
        return value_msg(kind, value)

    outcomes = {'applied': 0, 'refused': 0}

    def send_one(key: str, value: ParameterValue) -> None:
        before = snapshot(node, [key])
        request = SetParameters.Request(parameters=[ParameterMsg(name=key, value=value)])
        (result,) = lab.call(single, request).results
        check(node, [(key, value)], result, before)
        outcomes['applied' if result.successful else 'refused'] += 1
        restore(node, before)

    # a deterministic sweep of every key's edges first, then random updates
    for key in declared:
        for kind, value in edge_values(descriptors[key]):
            send_one(key, value_msg(kind, value))

    @settings(max_examples=300, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def one_update(data):
        if data.draw(st.integers(0, 3)) == 0:                  # an atomic set of 2-3 keys
            chosen = data.draw(st.lists(keys, min_size=2, max_size=3, unique=True))
            updates = [(k, value_for(data, k)) for k in chosen]
            before = snapshot(node, chosen)
            request = SetParametersAtomically.Request(
                parameters=[ParameterMsg(name=k, value=v) for k, v in updates])
            result = lab.call(atomic, request).result
            check(node, updates, result, before)
            outcomes['applied' if result.successful else 'refused'] += 1
            restore(node, before)
        else:
            key = data.draw(keys)
            send_one(key, value_for(data, key))

    one_update()
    assert outcomes['applied'] >= 40 and outcomes['refused'] >= 40, outcomes
    # still running: the node keeps publishing (twin/rig follow the drive at rest)
    n = len(received)
    assert lab.spin_until(lambda: len(received) > n + 5, 3.0)
    if drive is not None:
        assert node.model_time_ns is not None
