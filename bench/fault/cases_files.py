"""Offline checks, lab stopped: the SIGKILLed recording of a) and damaged files (f).

a) ``recover()`` copies every readable message of the killed file and ``drill-twin
analyze`` opens the copy. f) truncated and byte-flipped copies of the SIGTERM recording
of b) and the killed file through ``drill-twin analyze``, ``drill-twin replay --rate 50``
and ``recover()``: exit 0 (partial result) or 2 (one-line error), within a timeout,
without a traceback.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
import re
import sys
from typing import TYPE_CHECKING

from common import CmdResult, run_cmd
from fault.recordings import damaged_variants, read_recording

if TYPE_CHECKING:
    from fault.session import FaultBench

RECOVER_SCRIPT = Path(__file__).resolve().with_name('recover_copy.py')


def tool_cmds(bench: FaultBench, path: Path, tag: str) -> list[tuple[str, list[str], float]]:
    """(tool, command, timeout s) of analyze, replay and recover on ``path``."""
    py = sys.executable
    cli = str(Path(bench.args.bin_dir) / 'drill-twin')
    return [('analyze', [cli, 'analyze', str(path), '--out', str(bench.work / f'an_{tag}')],
             120.0),
            ('replay', [cli, 'replay', str(path), '--rate', '50', '--no-progress'], 60.0),
            ('recover', [py, str(RECOVER_SCRIPT), str(path),
                         str(bench.work / f'rec_{tag}.mcap')], 60.0)]


def one_line(tool: str, r: CmdResult) -> str:
    """The line of a tool's output that says what it did (or how it failed)."""
    if r.timed_out:
        return f'TIMEOUT after {r.wall:.0f} s'
    if r.traceback:
        lines = [ln for ln in r.err.splitlines() if ln.strip()]
        return 'TRACEBACK: ' + (lines[-1] if lines else '?')
    lines = [ln.strip() for ln in (r.out + '\n' + r.err).splitlines() if ln.strip()]
    keys = {'analyze': ('error', 'analysed'), 'replay': ('error', 'replayed'),
            'recover': ('error', 'recovered')}[tool]
    for key in keys:
        for ln in lines:
            if key in ln and 'warning' not in ln[:30]:
                return ln
    return lines[-1] if lines else '(no output)'


def run_tools(bench: FaultBench, jobs: list[tuple[str, str, list[str], float]]) -> list:
    """(label, tool, args, timeout) -> results, two at a time."""
    def run(job):
        label, tool, cmd, timeout = job
        return label, tool, run_cmd(cmd, timeout, bench.env)
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(run, jobs))


def offline(bench: FaultBench) -> None:
    """Recovery of the SIGKILLed file (a) and the damaged files (f), lab stopped."""
    jobs = []
    if 'a' in bench.args.cases and bench.killed_file is not None:
        rec = bench.work / 'a_recovered.mcap'
        jobs.append(('a', 'recover', [sys.executable, str(RECOVER_SCRIPT),
                                      str(bench.killed_file), str(rec)], 60.0))
    if 'f' in bench.args.cases:
        src = bench.complete_file
        if src is None:
            src = bench.work / 'simulated.mcap'
            print('\n(f) no live recording of b: simulating one')
            run_cmd([str(Path(bench.args.bin_dir) / 'drill-twin'), 'simulate',
                     '--duration', '6', '--out', str(src), '--overwrite'], 120.0,
                    bench.env)
        variants = damaged_variants(src, bench.work / 'damaged', bench.quick,
                                    bench.killed_file)
        for i, (label, path) in enumerate(variants):
            for tool, cmd, timeout in tool_cmds(bench, path, f'f{i}'):
                jobs.append((label, tool, cmd, timeout))
    if not jobs:
        return
    a_jobs = [j for j in jobs if j[0] == 'a']
    if a_jobs:
        print('\n(a) recover() the SIGKILLed file, then drill-twin analyze the copy')
        (_, _, r), = run_tools(bench, a_jobs)
        rec = bench.work / 'a_recovered.mcap'
        readable = None
        if bench.killed_file is not None:
            recorded, _ = read_recording(bench.killed_file)
            readable = sum(len(v[0]) for v in recorded.values())
        m = re.search(r'recovered (\d+) messages', r.out)
        copied = int(m.group(1)) if m else None
        print(f'  recover: rc {r.rc}, {one_line("recover", r)}')
        an = run_cmd([str(Path(bench.args.bin_dir) / 'drill-twin'), 'analyze', str(rec),
                      '--out', str(bench.work / 'an_a_recovered')], 120.0, bench.env)
        head = one_line('analyze', an)
        print(f'  analyze: rc {an.rc} in {an.wall:.1f} s: ' + ' | '.join(
            ln.strip() for ln in an.out.splitlines()[:3]))
        bench.add('a', 'recover() + analyze of the killed file',
                  'copy = readable msgs; analyze rc 0',
                  f'{copied} of {readable} copied; analyze rc {an.rc}',
                  r.rc == 0 and copied == readable and an.rc == 0 and not an.traceback,
                  '' if an.rc == 0 else head)
    f_jobs = [j for j in jobs if j[0] != 'a']
    if f_jobs:
        print(f'\n(f) damaged recordings: {len(f_jobs) // 3} files x analyze / replay '
              '--rate 50 / recover')
        results = run_tools(bench, f_jobs)
        bad: dict[str, list[str]] = {'analyze': [], 'replay': [], 'recover': []}
        count: dict[str, int] = {k: 0 for k in bad}
        worst: dict[str, float] = {k: 0.0 for k in bad}
        for label, tool, r in results:
            line = one_line(tool, r)
            ok = not r.timed_out and not r.traceback and r.rc in (0, 2)
            count[tool] += 1
            worst[tool] = max(worst[tool], r.wall)
            if not ok:
                bad[tool].append(f'{label}: {line}')
            print(f'  {label:<38} {tool:<8} rc {str(r.rc):>4} {r.wall:5.1f} s  '
                  f'{line[:150]}{"" if ok else "   <-- FAIL"}')
        for tool in ('analyze', 'replay', 'recover'):
            bench.add('f', f'damaged files: {tool}',
                      'rc 0/2, no hang, no traceback',
                      f'{count[tool] - len(bad[tool])}/{count[tool]} ok, slowest '
                      f'{worst[tool]:.1f} s', not bad[tool], '; '.join(bad[tool])[:300])
