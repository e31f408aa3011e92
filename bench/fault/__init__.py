"""Fault injection on the live lab run as separate processes (``bench/fault_injection.py``).

``lab`` runs the executables, ``probe`` is the script's own ROS node, ``recordings`` reads
and damages MCAP files, ``session`` holds a run's state, ``cases_*`` inject the faults,
``report`` prints the table and ``cli`` ties them together. Cases and bounds:
``bench/README.md``.
"""
