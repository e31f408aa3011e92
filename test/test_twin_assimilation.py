"""The twin node assimilates the lab's instruments by default and publishes what the filter
does: /twin/innovation, /twin/parameters and the estimator figures of /twin/performance."""
from __future__ import annotations

import math

import numpy as np

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from drill_twin.contract import INNOVATION_JOINTS  # noqa: E402
from drill_twin.contract.stamps import stamp_to_ns  # noqa: E402
from drill_twin.nodes.rig import RigNode  # noqa: E402
from drill_twin.nodes.sensors import AccelerometerNode, StrainGaugeNode  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode  # noqa: E402
from drill_twin.nodes.twin import TwinNode  # noqa: E402


def _collect(node, msg_type, topic, depth=5000):
    got = []
    node.create_subscription(msg_type, topic, got.append, depth)
    return got


def _values(msg):
    return {kv.key: kv.value for kv in msg.status[0].values}


def test_twin_assimilates_by_default_and_publishes_the_estimator_topics(lab):
    lab.add(ServoDriveNode, params={'enabled_on_start': True})
    rig = lab.add(RigNode, params={'unbalance.radius': 0.055, 'drive_timeout': 5.0})
    lab.add(AccelerometerNode)
    lab.add(StrainGaugeNode)
    twin = lab.add(TwinNode, params={'drive_timeout': 5.0})
    probe = lab.probe()
    truth = _collect(probe, JointState, 'rig/truth')
    states = _collect(probe, JointState, 'twin/state')
    innov = _collect(probe, JointState, 'twin/innovation')
    params = _collect(probe, DiagnosticArray, 'twin/parameters', 10)
    perf = _collect(probe, DiagnosticArray, 'twin/performance', 10)
    assert twin.assimilating
    pub = probe.create_publisher(Float64, 'drive/command', 10)
    assert lab.spin_until(lambda: pub.get_subscription_count() > 0, 5.0)
    pub.publish(Float64(data=5.236))
    probe.create_timer(1.0, lambda: pub.publish(Float64(data=5.236)))  # within the watchdog
    assert lab.spin_until(lambda: len(params) >= 6 and len(perf) >= 6, 15.0)
    assert rig.model_time_ns
    # innovations: the three measured components, measured samples with finite std
    assert list(innov[-1].name) == list(INNOVATION_JOINTS)
    used = [m for m in innov if m.effort[1] > 0]
    assert len(used) > 0.5 * len(innov) > 500, (len(used), len(innov))
    assert all(math.isfinite(v) and v > 0 for m in used[-100:] for v in m.velocity)
    nis = np.array([m.effort[0] / m.effort[1] for m in used[-500:]])
    assert 0.2 < np.median(nis) < 3.0, np.median(nis)  # consistent, not merely finite
    # the estimate follows the rig: same stamps, position within a millimetre RMS over the
    # last 0.5 s of 6 s at 50 rpm, the twin starting 10 % off in m*e (quiet machine: RMS
    # 0.09-0.69 mm on a 3-4.5 mm orbit; the filter's own position std there is ~0.2 mm)
    by_stamp = {stamp_to_ns(m.header.stamp): m for m in truth}
    pairs = [(by_stamp[stamp_to_ns(m.header.stamp)], m) for m in states[-500:]
             if stamp_to_ns(m.header.stamp) in by_stamp]
    assert len(pairs) > 300
    err = np.array([math.hypot(r.position[0] - s.position[0], r.position[1] - s.position[1])
                    for r, s in pairs])
    rms = math.sqrt(np.mean(err ** 2))
    assert rms < 1e-3 and err.max() < 2e-3, (rms, err.max(), twin.estimator.counters)
    # parameters with value, std, unit, prior, prior std and whether the data informed them
    p = _values(params[-1])
    for key in ('unbalance.me', 'unbalance.phase', 'unbalance.radius', 'mud.damping',
                'shaft.lateral_stiffness'):
        assert {f'{key}{s}' for s in ('', '.std', '.unit', '.prior', '.prior_std',
                                      '.informed')} <= set(p)
    assert p['unbalance.me.unit'] == 'kg*m'
    assert p['unbalance.me.informed'] == 'true'
    assert float(p['unbalance.me.std']) < float(p['unbalance.me.prior_std'])
    v = {k: float(x) for k, x in _values(perf[-1]).items()}
    assert v['assimilating'] == 1.0 and v['updates'] > 500 and v['filter_resets'] == 0, v


def test_open_loop_parameter_switches_the_filter_off(lab):
    lab.add(ServoDriveNode, params={'enabled_on_start': True})
    twin = lab.add(TwinNode, params={'estimator.enabled': False})
    probe = lab.probe()
    innov = _collect(probe, JointState, 'twin/innovation')
    perf = _collect(probe, DiagnosticArray, 'twin/performance', 10)
    assert lab.spin_until(lambda: len(perf) >= 2, 5.0)
    assert not twin.assimilating and not innov
    assert float(_values(perf[-1])['assimilating']) == 0.0
