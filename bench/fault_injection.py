"""Fault injection on the live lab run as separate processes; a table of bound vs measured.

Each lab node runs as its own executable on a private ``ROS_DOMAIN_ID`` (``LOCALHOST``
discovery) while a probe node commands the drive and counts every message; the faults
(recorder, twin, rig and drive killed or stopped, a command flood, damaged recordings)
and their bounds are listed in ``bench/README.md``. Exits 1 if any check fails.

Run: ``python bench/fault_injection.py [--quick] [--cases abcdef] [--domain-id N] [--keep]
[--fastdds-transports UDPv4]``.
"""
import sys

from fault.cli import main

if __name__ == '__main__':
    sys.exit(main())
