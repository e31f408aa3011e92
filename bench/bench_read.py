"""Reading a contract recording: the columnar reader against mcap's and rosbags' readers.

Side by side on one file (simulated first unless ``--recording``): the columnar read of
the contract topics, ``load_recording`` (columns, time base, sampling flags), the linear
reader with a Python call per message (``extract.read_raw``, the unindexed-file path), the mcap
library's Python reader iterating the messages without decoding, and rosbags decoding the
contract topics (one run each for the slow readers), in wall and CPU time (all threads;
the share of a loaded machine this process got does not enter it); then the peak memory of
``load_recording`` in a fresh process (peak RSS, ``VmHWM``, over the import baseline, and
the tracemalloc peak) against the bytes of the decoded arrays.
Run: ``python bench/bench_read.py [--duration 60] [--repeats 5] [--recording FILE.mcap]``.
Figures: ``bench/README.md``.
"""
import contextlib
import io
import json
from pathlib import Path
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

from common import arg_parser, timed
from drill_twin.cli.main import main as cli_main
from drill_twin.contract import TOPICS
from drill_twin.recording.columnar import read_columnar
from drill_twin.recording.dataset import load_recording
from drill_twin.recording.extract import read_raw
from drill_twin.recording.summary import summary

_PEAK = """
import json, sys, warnings
warnings.simplefilter('ignore')
from drill_twin.recording.dataset import load_recording


def hwm_kb():
    with open('/proc/self/status') as f:
        return int(next(line for line in f if line.startswith('VmHWM')).split()[1])


with open('/proc/self/clear_refs', 'w') as f:
    f.write('5')                 # restart the peak: it is inherited from the parent
base = hwm_kb()
if sys.argv[2] == 'trace':
    import tracemalloc
    tracemalloc.start()
rec = load_recording(sys.argv[1])
traced = tracemalloc.get_traced_memory()[1] if sys.argv[2] == 'trace' else 0
nbytes = sum(s.t_ns.nbytes + sum(c.nbytes for c in s.columns.values())
             for s in rec.streams.values())
print(json.dumps({'base_kb': base, 'peak_kb': hwm_kb(), 'arrays': nbytes, 'traced': traced}))
"""


def _peak(path: str, how: str = 'rss') -> dict:
    out = subprocess.run([sys.executable, '-c', _PEAK, path, how], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def _mcap_iterate(path: str) -> int:
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def _rosbags_decode(path: str) -> int:
    from mcap.reader import make_reader
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    n = 0
    with open(path, 'rb') as f:
        for schema, _, message in make_reader(f).iter_messages(topics=list(TOPICS)):
            store.deserialize_cdr(message.data, schema.name)
            n += 1
    return n


def main(argv=None):
    parser = arg_parser(__doc__)
    parser.add_argument('--duration', type=float, default=60.0, help='s of model time')
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--recording', help='use this MCAP file instead of simulating')
    args = parser.parse_args(argv)
    warnings.simplefilter('ignore')
    with tempfile.TemporaryDirectory() as tmp:
        path = args.recording
        if path is None:
            path = str(Path(tmp) / 'bench.mcap')
            with contextlib.redirect_stdout(io.StringIO()):
                cli_main(['simulate', '--duration', f'{args.duration:g}', '--out', path,
                          '--no-progress'])
        info = summary(path)
        n_contract = sum(v['count'] for t, v in info['topics'].items() if t in TOPICS)
        size = Path(path).stat().st_size / 1e6
        print(f'recording: {info["duration_s"]:g} s, {info["message_count"]} messages '
              f'({n_contract} on contract topics), {size:.0f} MB')
        rows = []
        for name, fn, repeats in (
                ('columnar read (contract topics)',
                 lambda: read_columnar([path], list(TOPICS), None, None), args.repeats),
                ('load_recording', lambda: load_recording(path), args.repeats),
                ('per-message raw reader (read_raw)',
                 lambda: read_raw([path], list(TOPICS), None, None), 1),
                ('mcap reader, no decoding', lambda: _mcap_iterate(path), 1),
                ('rosbags decoding the contract topics', lambda: _rosbags_decode(path), 1)):
            walls, cpus = [], []
            for _ in range(repeats):
                cpu = time.process_time()
                walls.append(timed(fn)[1])
                cpus.append(time.process_time() - cpu)
            rows.append((name, statistics.median(walls), statistics.median(cpus), repeats))
        base, base_cpu = rows[0][1], rows[0][2]
        print(f'{"reader":<38}{"runs":>5}{"s":>8}{"M msg/s":>9}{"x col.":>8}{"CPU s":>8}'
              f'{"M msg/CPU-s":>13}{"x col.":>8}')
        for name, med, cpu, repeats in rows:
            print(f'{name:<38}{repeats:>5}{med:>8.3f}{n_contract / med / 1e6:>9.2f}'
                  f'{med / base:>8.1f}{cpu:>8.3f}{n_contract / cpu / 1e6:>13.2f}'
                  f'{cpu / base_cpu:>8.1f}')
        load = _peak(path)
        grown = (load['peak_kb'] - load['base_kb']) * 1024
        print(f'peak memory of load_recording: {grown / 1e6:.0f} MB above the import '
              f'baseline ({load["base_kb"] / 1024:.0f} MB); decoded arrays '
              f'{load["arrays"] / 1e6:.0f} MB; ratio {grown / load["arrays"]:.2f}')
        traced = _peak(path, 'trace')['traced']
        print(f'peak of the Python allocations (tracemalloc): {traced / 1e6:.0f} MB, ratio '
              f'{traced / load["arrays"]:.2f} (the rest of the RSS peak: freed chunk buffers '
              'the allocator keeps)')


if __name__ == '__main__':
    main()
