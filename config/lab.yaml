# ROS 2 parameter file of the simulated lab.
#   drill-twin lab                      (uses this file unless --config says otherwise)
#   ros2 run drill_twin rig --ros-args --params-file config/lab.yaml   (any executable)
# Sections are node names; '/**' applies to every node. Model keys not set here keep the
# documented defaults of config/defaults.yaml.
/**:
  ros__parameters:
    sensors.rate: 1000.0
servo_drive:
  ros__parameters:
    # the live lab feeds the drive at 10 Hz: if commands stop for 1 s the drive ramps to 0
    watchdog_timeout: 1.0
    # only the lab's operator commands the drive (README, "Security"); the e-stop stays
    # open to every node
    allowed_commanders: [operator]
    estop_open_to_all: true
    drive.max_speed: 31.416
    drive.max_acceleration: 10.0
rig:
  ros__parameters:
    # the "true" apparatus, off the nominal values the twin assumes (unbalance radius
    # +10 %, mud damping -20 %, lateral stiffness +10 %): the twin's estimator tracks them
    # (/twin/parameters) and its state follows the rig (residuals on /analysis/metrics)
    unbalance.radius: 0.055
    mud.damping: 0.08
    shaft.lateral_stiffness: 9.9
twin:
  ros__parameters:
    unbalance.radius: 0.05
    mud.damping: 0.1
    shaft.lateral_stiffness: 9.0
    # the twin assimilates /rig/accel and /rig/torque; false: open-loop prediction
    estimator.enabled: true
