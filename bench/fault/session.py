"""The state of one fault-injection run and the lab operations the cases share."""
from __future__ import annotations

import argparse
import math
from pathlib import Path
import re
import time
from typing import Any, Optional

import yaml

from common import wait_until
from drill_twin.contract.units import NS_PER_S as NS
from fault.lab import LAB_NODES, Lab
from fault.probe import TOPICS, Probe
from fault.report import Row, print_row

SPEED = 10.472          # rad/s (100 rpm), the run speed
#: topics the lab must be publishing before the cases start
READY_TOPICS = ('/drive/state', '/rig/truth', '/rig/accel', '/rig/torque', '/twin/state',
                '/analysis/accel_filtered', '/diagnostics')
JOIN_RE = re.compile(r'\[(\d+)\.(\d+)\] \[recorder\]: recording (\S+) \[')


class FaultBench:
    """Arguments, lab, probe, the limits read from the parameter file, the result rows."""

    def __init__(self, args: argparse.Namespace, workdir: Path, env: dict):
        self.args, self.work, self.env = args, workdir, env
        self.quick = args.quick
        self.rec_s = 3.0 if self.quick else 6.0
        self.outage_s = 1.5 if self.quick else 2.5
        self.rows: list[Row] = []
        self.lab = Lab(Path(args.bin_dir), Path(args.params), workdir, env)
        self.probe: Optional[Probe] = None
        self.killed_file: Optional[Path] = None
        self.complete_file: Optional[Path] = None
        self.recorder_file: Optional[Path] = None
        self.cmd_matched = 0
        params = yaml.safe_load(Path(args.params).read_text()) or {}

        def param(node: str, key: str, default: float) -> float:
            for sec in (node, '/**'):
                v = ((params.get(sec) or {}).get('ros__parameters') or {}).get(key)
                if v is not None:
                    return float(v)
            return default
        from drill_twin.config import Config
        cfg = Config()
        self.max_speed = param('servo_drive', 'drive.max_speed', cfg.drive.max_speed)
        self.max_acc = param('servo_drive', 'drive.max_acceleration',
                             cfg.drive.max_acceleration)
        self.tau = param('servo_drive', 'drive.time_constant', cfg.drive.time_constant)
        self.drive_rate = param('servo_drive', 'publish_rate', 100.0)
        self.flush_s = param('recorder', 'flush_interval', 1.0)
        self.drive_timeout = max(param('rig', 'drive_timeout', 0.5),
                                 param('twin', 'drive_timeout', 0.5))
        self.compare_topics = list(TOPICS)

    def add(self, *args: Any, **kwargs: Any) -> Row:
        """Record and print one check (arguments of :class:`~fault.report.Row`)."""
        row = Row(*args, **kwargs)
        self.rows.append(row)
        print_row(row)
        return row

    # -- lab ------------------------------------------------------------------------------
    def start_lab(self) -> None:
        """Start the probe and the lab; enable the drive and bring it to SPEED."""
        print(f'lab: {len(LAB_NODES)} executables + recorder, ROS_DOMAIN_ID='
              f'{self.env["ROS_DOMAIN_ID"]}, logs in {self.work}')
        self.probe = Probe()
        for name in LAB_NODES:
            self.lab.start(name)
        t0 = time.monotonic()
        # a start-up bound, not a speed figure: the twin took over 60 s at load 28
        ok = wait_until(lambda: all(len(self.probe.logs[t].recv) for t in READY_TOPICS)
                        or not all(self.lab.alive(n) for n in LAB_NODES), 180.0)
        dead = [n for n in LAB_NODES if not self.lab.alive(n)]
        if not ok or dead:
            missing = [t for t in READY_TOPICS if not len(self.probe.logs[t].recv)]
            tails = {n: self.lab.log_text(n)[-400:] for n in dead}
            raise RuntimeError(f'lab did not come up: dead {dead} {tails}, silent {missing}')
        done, msg = self.probe.enable(True)
        if not done:
            raise RuntimeError(f'drive enable failed: {msg}')
        self.probe.speed = SPEED
        reached = self.probe.wait_speed(SPEED, 0.01, SPEED / self.max_acc + 5.0)
        if reached is None:
            raise RuntimeError(f'drive did not reach {SPEED} rad/s '
                               f'(at {self.probe.drive_speed()})')
        print(f'lab up in {time.monotonic() - t0:.1f} s; drive enabled, at {SPEED} rad/s')

    def start_recorder(self, path: Path) -> int:
        """Start the recorder on ``path``; returns when it has joined every compared topic."""
        t = self.lab.start('recorder', f'output:={path}', 'overwrite:=true')
        self.recorder_file = path
        wanted = [t_ for t_ in self.compare_topics if t_ != '/drive/command'
                  or self.probe_hears_itself()]
        ok = self.lab.wait_log('recorder', lambda text: all(
            f'recording {topic} [' in text for topic in wanted), 30.0)
        if not ok:
            if not self.lab.alive('recorder'):
                raise RuntimeError(f'recorder exited: {self.lab.log_text("recorder")[-500:]}')
            print('  warning: the recorder has not joined every topic after 30 s')
        time.sleep(0.5)   # the joins' first messages
        # a writer's matched-reader count is what DDS really connected (the graph only
        # lists endpoints): the script's /drive/command writer should see the recorder
        self.cmd_matched = self.probe.cmd_pub.get_subscription_count()
        return t

    def joined(self) -> dict[str, int]:
        """topic -> time (ns) the current recorder logged joining it."""
        return {m.group(3): int(m.group(1)) * NS + int(m.group(2).ljust(9, '0')[:9])
                for m in JOIN_RE.finditer(self.lab.log_text('recorder'))}

    def probe_hears_itself(self) -> bool:
        """Whether the probe receives its own /drive/command."""
        return len(self.probe.logs['/drive/command'].recv) > 0

    def restart_drive(self) -> tuple[float, float, dict]:
        """Start servo_drive, enable it, command SPEED.

        Returns (enable s, at-speed s) from the start and the first rig/twin performance
        reports after the drive reached its speed.
        """
        t0 = self.lab.start('servo_drive')
        ok, msg = self.probe.enable(True, 30.0)
        t_en = time.time_ns()
        if not ok:
            raise RuntimeError(f'restarted drive: enable failed: {msg}')
        self.probe.speed = SPEED
        t_at = self.probe.wait_speed(SPEED, 0.01, SPEED / self.max_acc + 5.0, after_ns=t_en)
        if t_at is None:
            raise RuntimeError('restarted drive did not reach speed')
        perf = self.wait_perf(t_at + int(0.2 * NS))
        return (t_en - t0) / NS, (t_at - t0) / NS, perf

    @staticmethod
    def perf_text(perf: dict) -> str:
        """The drive fields of the rig's and twin's performance reports, one line."""
        out = []
        for p, v in perf.items():
            if v is None:
                out.append(f'{p}: no report')
                continue
            drops = {k[len('drive_dropped_'):]: v[k] for k in v
                     if k.startswith('drive_dropped_') and v[k]}
            out.append(f'{p}: stale {v.get("drive_stale", math.nan):g}, speed '
                       f'{v.get("drive_speed_rad_s", math.nan):g}'
                       + (f', dropped {drops}' if drops else ''))
        return '; '.join(out)

    def follows(self, perf: dict, speed: float) -> bool:
        """Whether every performance report has a fresh drive state at ``speed``."""
        return all(v is not None and v.get('drive_stale') == 0.0
                   and abs(v.get('drive_speed_rad_s', math.nan) - speed) < 0.01
                   for v in perf.values())

    def wait_perf(self, t_ns: int, timeout: float = 8.0) -> dict[str, Optional[dict]]:
        """The first rig and twin performance reports received after ``t_ns``."""
        def first() -> dict[str, Optional[dict]]:
            return {p: next((v for recv, v in items if recv > t_ns), None)
                    for p, items in self.probe.perf.items()}
        wait_until(lambda: all(v is not None for v in first().values()),
                   timeout + max(0.0, (t_ns - time.time_ns()) / NS))
        return first()
