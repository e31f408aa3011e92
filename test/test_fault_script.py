"""The fault-injection script's quick mode, as CI runs it: every check passes.

``bench/fault_injection.py --quick --restarts 2`` runs the lab as separate executables,
injects every fault of ``bench/README.md`` (recorder, twin, rig and drive killed or
stopped, a command flood, damaged recordings) and SIGKILLs + restarts each node twice
(case r: drive, rig, twin, recorder, analysis, sensors), then prints one row per check and
exits 1 if any fails. The bounds in the script are correctness bounds with margin (a
restart reconnects within 5 s, ...), never speed measurements. The 20-restart figures are
a bench run (``--restarts 20``), not this test.

CI runs it (marked ``slow``): the whole quick mode -- cases a-f and case r for every
node. It passed 28/28 checks in three runs in a row on the quiet 2-core machine
(2026-12-24, 183-199 s each); under load (2026-12-23, load 7-10) it had 19 PASS / 9 FAIL.
The analysis' restarts were left out of CI until 2026-12-25: the script's probe, the one
participant on rmw's defaults (3 s announcements), heard a restarted analysis 1.3-2.6 s
late in half of the restarts (once not within 5 s in a fresh-clone CI run); on the
package's profile, like every lab process, 10/10 within 0.96 s (bench/README.md).
"""
from __future__ import annotations

import os
from pathlib import Path
import re
import signal
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / 'bench' / 'fault_injection.py'
RESTART_NODES = ('servo_drive', 'rig', 'twin', 'recorder', 'analysis', 'sensors')
#: a bound against a hung run, not a speed figure: the --quick part alone took 397 s at
#: load 15-21 on the 2 shared cores (estimated ~5 min for the whole run on a free machine)
TIMEOUT_S = 1500.0
#: a table row's first line: case letter, fault column (44 wide), ..., PASS/FAIL
ROW_RE = re.compile(r'^(?P<case>[a-z])  (?P<fault>.{44})(?P<rest>.*?)(?P<result>PASS|FAIL)$')


def run_script(*args: str, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    """Run the script; on a timeout SIGTERM it (it stops its lab), then SIGKILL."""
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.pop('ROS_DOMAIN_ID', None)        # the script picks a private domain
    proc = subprocess.Popen([sys.executable, str(SCRIPT), *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
        pytest.fail(f'the fault script ran over {timeout:g} s:\n{out[-6000:]}')
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, '')


def table_rows(out: str) -> list[tuple[str, str, bool]]:
    """(case, first line of the row, passed) of the script's final table."""
    tail = out[out.rfind('\nfault injection: '):]
    rows = []
    for line in tail.splitlines():
        m = ROW_RE.match(line.rstrip())
        if m:
            rows.append((m['case'], m['fault'].strip(), m['result'] == 'PASS'))
    return rows


def check_run(tmp_path, cases: str, nodes: tuple[str, ...], *extra: str) -> None:
    """Run the script on ``cases`` (r restarting ``nodes`` twice): every row passes."""
    run = run_script('--quick', '--cases', cases, '--restarts', '2',
                     '--restart-nodes', ','.join(nodes), *extra)
    (tmp_path / 'fault_injection.log').write_text(run.stdout)   # the whole run, kept
    rows = table_rows(run.stdout)
    assert rows, f'no result table (exit {run.returncode}):\n{run.stdout[-6000:]}'
    assert {case for case, _, _ in rows} >= set(cases), rows
    for node in nodes:
        assert any(case == 'r' and text.startswith(f'{node} SIGKILL + restart x2')
                   for case, text, _ in rows), f'no restart row for {node}: {rows}'
    failed = [text for _, text, ok in rows if not ok]
    # the checks as the script printed them, with what each measured
    checks = '\n'.join(line for line in run.stdout.splitlines()
                       if '-> [FAIL]' in line or '#' in line and 'reconnect' in line)
    assert not failed and run.returncode == 0, \
        f'{len(failed)} check(s) failed: {failed}\n{checks}\n{run.stdout[-3000:]}'


def test_the_table_parser_reads_the_scripts_rows():
    """The rows the test judges are the script's: a table as print_table writes it."""
    sys.path.insert(0, str(REPO / 'bench'))
    try:
        from fault.report import Row, print_table
    finally:
        sys.path.remove(str(REPO / 'bench'))
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_table([Row('r', 'rig SIGKILL + restart x2', '2/2 reconnect', '2/2', True),
                     Row('a', 'recorder SIGKILL: a very long fault text that wraps onto '
                         'a second line of the table', 'bound', 'measured', False)],
                    12.0, True)
    rows = table_rows('noise\n' + buf.getvalue())
    assert [(c, ok) for c, _, ok in rows] == [('r', True), ('a', False)]
    assert rows[0][1] == 'rig SIGKILL + restart x2'
    assert rows[1][1].startswith('recorder SIGKILL: a very long')


@pytest.mark.slow
def test_the_fault_script_quick_mode_passes_every_check(tmp_path):
    check_run(tmp_path, 'abcdefr', RESTART_NODES)
