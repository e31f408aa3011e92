"""McapRecorder.write (dict -> CDR) vs write_raw (pre-serialised CDR), messages/s.

JointState and Imu, medians of 5 interleaved runs of N messages each to a fresh zstd,
indexed file: ``write`` and ``write_raw`` with the default ``direct`` engine (records
packed into the chunk buffer), ``write_raw`` with the ``mcap`` engine (through
``mcap.writer.Writer``), the ratio direct/mcap, and a bare ``mcap`` Writer loop on the
same bytes as the library's floor; rates are messages per CPU-second of the writing
thread (``time.thread_time``: less sensitive to a shared, loaded machine than wall
time). Run: ``python bench/bench_mcap_io.py [N]``.
Figures: ``bench/README.md``.
"""
from __future__ import annotations

import os
import statistics
import tempfile
import time

from mcap.writer import Writer

from common import arg_parser
from drill_twin.contract import msgdefs
from drill_twin.contract.stamps import stamp_dict
from drill_twin.recording import cdr
from drill_twin.recording.writer import McapRecorder

T0 = 1_700_000_000_000_000_000
RUNS = 5


def joint_state(i: int) -> dict:
    """A /twin/state-like message."""
    return {'header': {'stamp': stamp_dict(T0 + i * 1_000_000), 'frame_id': ''},
            'name': ['rotor_x', 'rotor_y', 'rotor_twist'],
            'position': [1e-3 * i, -2e-3 * i, 0.01], 'velocity': [0.1, -0.2, 0.0],
            'effort': []}


def imu(i: int) -> dict:
    """A /rig/accel-like message."""
    return {'header': {'stamp': stamp_dict(T0 + i * 1_000_000), 'frame_id': 'stator'},
            'orientation_covariance': [-1.0] + [0.0] * 8,
            'angular_velocity_covariance': [-1.0] + [0.0] * 8,
            'linear_acceleration': {'x': 0.01 * i, 'y': -0.02 * i, 'z': 0.0},
            'linear_acceleration_covariance': [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e9]}


def run(path: str, type_name: str, items: list, raw: bool, engine: str = 'direct') -> float:
    """Write ``items`` once; return messages/s."""
    t_start = time.thread_time()
    with McapRecorder(path, overwrite=True, engine=engine) as rec:
        rec.add_channel('/bench', type_name)
        put = rec.write_raw if raw else rec.write
        for i, item in enumerate(items):
            t = T0 + i * 1_000_000
            put('/bench', item, t, t)
    return len(items) / (time.thread_time() - t_start)


def run_bare(path: str, type_name: str, blobs: list) -> float:
    """Baseline: the mcap Writer alone, same bytes, chunk size and compression."""
    t_start = time.thread_time()
    with open(path, 'wb') as f:
        writer = Writer(f)
        writer.start(profile='ros2')
        schema = writer.register_schema(type_name, 'ros2msg',
                                        msgdefs.schema_text(type_name).encode())
        channel = writer.register_channel('/bench', 'cdr', schema)
        for i, blob in enumerate(blobs):
            t = T0 + i * 1_000_000
            writer.add_message(channel, t, blob, t)
        writer.finish()
    return len(blobs) / (time.thread_time() - t_start)


def main() -> None:
    """Print the table."""
    ap = arg_parser(__doc__)
    ap.add_argument('n', type=int, nargs='?', default=20_000, metavar='N',
                    help='messages per run (default 20000)')
    n = ap.parse_args().n
    print(f'{n} messages per run, median of {RUNS} runs')
    print(f'{"type":<28} {"write msg/s":>12} {"write_raw msg/s":>16} {"raw/dict":>9} '
          f'{"raw, mcap engine":>17} {"direct/mcap":>12} {"bare mcap msg/s":>16}')
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, 'bench.mcap')
        for type_name, make in (('sensor_msgs/msg/JointState', joint_state),
                                ('sensor_msgs/msg/Imu', imu)):
            dicts = [make(i) for i in range(n)]
            encode = cdr.encoder(type_name)
            blobs = [encode(d) for d in dicts]
            rates = {'dict': [], 'raw': [], 'mcap': [], 'bare': []}
            for _ in range(RUNS):  # interleaved, so drift affects all alike
                rates['dict'].append(run(path, type_name, dicts, raw=False))
                rates['raw'].append(run(path, type_name, blobs, raw=True))
                rates['mcap'].append(run(path, type_name, blobs, raw=True, engine='mcap'))
                rates['bare'].append(run_bare(path, type_name, blobs))
            w, r, m, b = (statistics.median(rates[k]) for k in ('dict', 'raw', 'mcap', 'bare'))
            print(f'{type_name:<28} {w:>12,.0f} {r:>16,.0f} {r / w:>9.2f} {m:>17,.0f} '
                  f'{r / m:>12.2f} {b:>16,.0f}')


if __name__ == '__main__':
    main()
