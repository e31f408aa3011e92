"""The configuration keys ``drill-twin calibrate`` can fit.

Their own module so that the command line lists them without importing the calibration
(scipy.optimize, scipy.interpolate and the numba model: ~0.75 s on every ``drill-twin``
command, whatever its subcommand).
"""
from __future__ import annotations

#: keys :func:`drill_twin.studies.calibrate.calibrate` fits (``--fit KEY``)
FIT_KEYS = ('unbalance.radius', 'unbalance.mass', 'shaft.lateral_stiffness',
            'shaft.lateral_damping', 'shaft.torsional_stiffness', 'shaft.torsional_damping',
            'rotor.mass', 'rotor.inertia', 'mud.damping', 'mud.velocity_ratio',
            'mud.added_mass', 'mud.stiffness', 'contact.friction')
