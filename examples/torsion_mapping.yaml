# Mapping for examples/daq_torsion.mat (MATLAB v5 vectors of a torsional rig).
# drill-twin import examples/daq_torsion.mat --mapping examples/torsion_mapping.yaml --out torsion.mcap
time: {column: time, unit: s}
start_time: 2018-06-01T09:30:00Z     # stamp of the first sample (UTC)
topics:
  /rig/torque:
    z: {column: bit_torque, unit: N*m}
  /drive/state:
    velocity: {column: top_speed, unit: rpm}        # the drive angle is integrated
  /rig/truth:
    # a derived column: the twist rate is bit speed - top speed (the file has absolute
    # speeds); the twist angle is integrated from it (0 at the first sample); x, y are
    # not measured (NaN)
    twist_rate: {expr: bit_speed - top_speed, unit: rpm}
extra:                                # carried as /daq/<name> (std_msgs/Float64), in SI
  bit_speed: {column: bit_speed, unit: rpm}
  wob: {column: wob, unit: N}
# every other column would be carried as /daq/<column> too; list here what to drop:
ignore: []
