"""Command line of ``bench/fault_injection.py``: arguments, environment, the run, the table."""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import shutil
import signal
import sys
import tempfile
import time
from typing import Optional

from common import kill_children
from fault.cases_drive import case_d, case_e
from fault.cases_files import offline
from fault.cases_models import case_c
from fault.cases_recorder import case_a, case_b
from fault.cases_restart import RESTART_NODES, case_r
from fault.lab import LAB_NODES, PARAMS
from fault.report import print_table
from fault.session import FaultBench

DESCRIPTION = 'Fault injection on the live lab run as separate processes.'
#: the cases run on the live lab, in this order (b first: on a lab where nothing was killed)
ONLINE = {'b': case_b, 'a': case_a, 'c': case_c, 'd': case_d, 'e': case_e, 'r': case_r}


def run(bench: FaultBench) -> int:
    """The online cases on the live lab, then the offline ones; 0 if every check passed."""
    t0 = time.monotonic()
    online = [c for c in ONLINE if c in bench.args.cases]
    try:
        if online:
            try:
                bench.start_lab()
            except RuntimeError as exc:     # a result too: no case can run
                bench.add('-', 'lab start', 'every node publishing', str(exc)[:300], False)
                online = []
            for case in online:
                try:
                    ONLINE[case](bench)
                except Exception as exc:  # noqa: BLE001 - a case failing is a result
                    bench.add(case, f'case {case} aborted', 'runs to the end',
                              f'{type(exc).__name__}: {exc}'[:200], False)
                    dead = [n for n in LAB_NODES if not bench.lab.alive(n)]
                    for name in dead:
                        print(f'  restarting {name} after the aborted case')
                        if name == 'servo_drive':
                            try:
                                bench.restart_drive()
                            except Exception:  # noqa: BLE001
                                pass
                        else:
                            bench.lab.start(name)
    finally:
        rcs = bench.lab.stop_all()
        if bench.probe is not None:
            bench.probe.close()
            bench.probe = None
    if rcs:
        print(f'\nlab stopped (SIGINT): exit status {rcs}')
    offline(bench)
    wall = time.monotonic() - t0
    print_table(bench.rows, wall, bench.quick)
    return 0 if bench.rows and all(r.ok for r in bench.rows) else 1


def parse_args(argv: Optional[list[str]]) -> argparse.Namespace:
    """The command line, checked (cases, domain id, executables present)."""
    p = argparse.ArgumentParser(description=DESCRIPTION)
    p.add_argument('--quick', action='store_true',
                   help='shorter recordings and outages, fewer damaged files')
    p.add_argument('--cases', default='abcdef',
                   help='subset of abcdefr (default: abcdef; r: the restarts)')
    p.add_argument('--restarts', type=int, default=0, metavar='N',
                   help='case r: SIGKILL + restart each node N times (adds r to --cases; '
                   'default 3 when r is given without it)')
    p.add_argument('--wait-dead-server', action='store_true',
                   help='case r: restart the drive every time only once its killed server '
                   'left the graph (as a supervisor with a restart delay would; default: '
                   'every second restart)')
    p.add_argument('--restart-delay', type=float, default=0.0, metavar='S',
                   help="case r: wait S s between the kill and the restart (a supervisor's "
                   'RestartSec; default 0: at once)')
    p.add_argument('--restart-nodes', default=','.join(RESTART_NODES),
                   help='case r: comma-separated nodes (default: %(default)s)')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID (default: 100 + pid %% 100)')
    p.add_argument('--params', default=str(PARAMS), help='parameter file (config/lab.yaml)')
    p.add_argument('--bin-dir', default=str(Path(sys.executable).parent),
                   help="directory of the executables (default: the interpreter's)")
    p.add_argument('--keep', action='store_true', help='keep the work directory')
    p.add_argument('--discovery-range', default='LOCALHOST',
                   choices=('LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT'),
                   help='ROS_AUTOMATIC_DISCOVERY_RANGE (default: %(default)s; rmw_fastrtps '
                   'adds the shared-memory transport under LOCALHOST whatever '
                   '--fastdds-transports says)')
    p.add_argument('--fastdds-transports', metavar='KIND',
                   help='FASTDDS_BUILTIN_TRANSPORTS for every process (e.g. UDPv4; '
                   'default: as in the environment)')
    args = p.parse_args(argv)
    if args.restarts < 0:
        p.error('--restarts must be >= 0')
    if args.restarts and 'r' not in args.cases:
        args.cases += 'r'
    if 'r' in args.cases and not args.restarts:
        args.restarts = 3
    if set(args.cases) - set('abcdefr'):
        p.error(f'--cases {args.cases!r}: letters of abcdefr only')
    bad = set(args.restart_nodes.split(',')) - set(RESTART_NODES)
    if bad:
        p.error(f'--restart-nodes: {", ".join(sorted(bad))}: expected of '
                f'{", ".join(RESTART_NODES)}')
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        p.error('--domain-id must be in [0, 232]')
    missing = [n for n in LAB_NODES + ('recorder', 'drill-twin')
               if not (Path(args.bin_dir) / n).exists()]
    if missing:
        p.error(f'{", ".join(missing)} not found in {args.bin_dir} (--bin-dir)')
    return args


def main(argv: Optional[list[str]] = None) -> int:
    """Run the fault injection; the exit status (1 if any check failed)."""
    args = parse_args(argv)
    domain = args.domain_id if args.domain_id is not None else 100 + os.getpid() % 100
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE=args.discovery_range, PYTHONUNBUFFERED='1',
               RCUTILS_LOGGING_BUFFERED_STREAM='0', RCUTILS_COLORIZED_OUTPUT='0')
    env.pop('ROS_STATIC_PEERS', None)
    if args.fastdds_transports:
        env['FASTDDS_BUILTIN_TRANSPORTS'] = args.fastdds_transports
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    if args.fastdds_transports:
        os.environ['FASTDDS_BUILTIN_TRANSPORTS'] = args.fastdds_transports
    os.environ.pop('ROS_STATIC_PEERS', None)
    workdir = Path(tempfile.mkdtemp(prefix='fault_injection_'))

    def on_signal(sig, _frame):
        raise SystemExit(128 + sig)
    signal.signal(signal.SIGTERM, on_signal)
    bench = FaultBench(args, workdir, env)
    rc = 1
    try:
        rc = run(bench)
    except KeyboardInterrupt:
        print('interrupted', file=sys.stderr)
        rc = 130
    finally:
        if bench.probe is not None:
            bench.probe.close()
        bench.lab.stop_all(3.0)
        kill_children()
        if args.keep or rc != 0:
            print(f'work directory kept: {workdir}')
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    return rc
