# Mapping for examples/daq_torsion.csv: names row + units row, so no unit is repeated here
# (a unit given here must agree with the file's). Backquotes name columns with spaces.
# drill-twin import examples/daq_torsion.csv --mapping examples/torsion_csv_mapping.yaml --out t.mcap
time: {column: Time}
start_time: 2018-06-01T09:30:00Z
topics:
  /rig/torque:
    z: {column: Bit torque}
  /drive/state:
    velocity: {column: Top speed}
  /rig/truth:
    twist_rate: {expr: '`Bit speed` - `Top speed`', unit: rpm}
# WOB is not named above: it is carried as /daq/WOB (N, from the units row). Bit speed
# is read by the expression, so it is not carried unless listed under extra.
