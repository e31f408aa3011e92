"""Per-message cost of a subscription callback's decoding: typed message vs raw CDR fields.

What a 1 kHz callback of the twin or the analysis pays before it does its work: rclpy's
deserialisation into the generated class (what a typed subscription does before calling
back) plus reading the fields, against ``drill_twin.nodes.raw`` reading the same fields
from the bytes a ``raw=True`` subscription hands over. Both interleaved in one process,
CPU time of this thread, median of ``--repeats`` rounds of ``--n`` messages.
Run: ``python bench/bench_raw_fields.py [--n 20000] [--repeats 7]``. Figures:
``bench/README.md``.
"""
from __future__ import annotations

import statistics
import time

from common import arg_parser, load_average
from drill_twin.contract import DRIVE_JOINT, ROTOR_JOINTS
from drill_twin.nodes.raw import imu_accel, JointValues


def _cases():
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Imu, JointState

    imu = Imu()
    imu.header.frame_id = 'stator'
    imu.linear_acceleration.x, imu.linear_acceleration.y = 0.3, -0.2
    imu.linear_acceleration_covariance = [4e-4, 0, 0, 0, 4e-4, 0, 0, 0, 1e9]
    joints = JointState(name=list(ROTOR_JOINTS) + [DRIVE_JOINT],
                        position=[1e-3] * (len(ROTOR_JOINTS) + 1),
                        velocity=[0.1] * (len(ROTOR_JOINTS) + 1))
    joints.header.frame_id = 'stator'
    imu_bytes, joint_bytes = serialize_message(imu), serialize_message(joints)
    jx, jy = ROTOR_JOINTS[0], ROTOR_JOINTS[1]

    def typed_imu():
        m = deserialize_message(imu_bytes, Imu)
        a = m.linear_acceleration
        return m.header.stamp.sec, m.header.frame_id, a.x, a.y

    def typed_joints():
        m = deserialize_message(joint_bytes, JointState)
        return m.position[m.name.index(jx)], m.position[m.name.index(jy)]

    read = JointValues((jx, jy))
    return {
        'Imu (accel x, y, stamp, frame)': (typed_imu, lambda: imu_accel(imu_bytes)),
        'JointState (2 joints by name)': (typed_joints, lambda: read(joint_bytes)),
    }


def _cost(fn, n: int) -> float:
    t0 = time.thread_time()
    for _ in range(n):
        fn()
    return (time.thread_time() - t0) / n * 1e6


def main() -> None:
    ap = arg_parser(__doc__)
    ap.add_argument('--n', type=int, default=20000)
    ap.add_argument('--repeats', type=int, default=7)
    args = ap.parse_args()
    print('load average', load_average())
    for name, (typed, raw) in _cases().items():
        costs = {'typed': [], 'raw': []}
        for _ in range(args.repeats):
            costs['typed'].append(_cost(typed, args.n))
            costs['raw'].append(_cost(raw, args.n))
        t, r = (statistics.median(costs[k]) for k in ('typed', 'raw'))
        print(f'{name:32s} typed {t:6.2f} us  raw {r:5.2f} us  ratio {t / r:5.1f}x  '
              f'(at 1 kHz: {t / 1000:.4f} vs {r / 1000:.4f} core)')


if __name__ == '__main__':
    main()
