# inalign: parameter file for the three nodes (the defaults). Load it with
#   ros2 run <pkg> <node> --ros-args --params-file inalign.yaml
# or give it to `inalign replay --params`, which reads it the same way. The `/**` section
# goes to every node: what alignment_node and strapdown_node share (the site, the aiding
# mode, the noise model, the detector) is written there once. A node's own section holds
# what only it has, and a value there replaces the `/**` one, because ROS 2 applies the
# sections in file order: keep `/**` first. Angles in degrees, noise in the inertial
# convention; write floats with a decimal point.
/**:
  ros__parameters:
    mode: full  # aiding: coarse, paper or full
    latitude_deg: 45.0  # latitude of the site, deg
    longitude_deg: 0.0  # longitude of the site, deg
    height_m: 0.0  # ellipsoidal height of the site, m
    declination_deg: 0.0  # magnetic declination, east positive, deg
    use_mag: true  # use the magnetometer for heading
    calibration_file: ''  # sensor calibration YAML applied first ('' = none)
    filter_rate_hz: 100.0  # EKF rate at rest (alignment; navigation when still), Hz
    detector_window_s: 0.2  # static detector window, s
    detector_false_alarm: 0.001  # static detector false-alarm probability
    detector_margin: 1.0  # factor on the static detector threshold
    detector_bias_sigmas: 2.0  # gyro-bias sigmas the detector tolerates
    zupt_sigma_m_s: 0.01  # zero-velocity update sigma, m/s
    mag_sigma_deg: 3.0  # magnetometer heading sigma per update, deg
    mag_rate_hz: 1.0  # magnetometer heading updates per second
    mag_heading_bias_sigma_deg: 2.0  # how far the magnetic reference itself may be off (residual iron, declination), deg
    mag_heading_bias_tau_s: 600.0  # correlation time of that error (it drifts as the unit moves and turns), s
    gyro_arw_deg_sqrt_h: [3.5, 3.5, 3.5]  # gyro angle random walk, deg/sqrt(h)
    gyro_bias_instability_deg_h: [20.0, 20.0, 20.0]  # gyro bias instability (Gauss-Markov sigma), deg/h
    gyro_bias_tau_s: [300.0, 300.0, 300.0]  # gyro bias correlation time, s
    gyro_bias_sigma_deg_s: [0.2, 0.2, 0.2]  # turn-on gyro bias uncertainty (prior), deg/s
    accel_vrw_m_s_sqrt_h: [0.12, 0.12, 0.12]  # accelerometer velocity random walk, m/s/sqrt(h)
    accel_bias_instability_mg: [0.5, 0.5, 0.5]  # accelerometer bias instability (Gauss-Markov sigma), mg
    accel_bias_tau_s: [100.0, 100.0, 100.0]  # accelerometer bias correlation time, s
    accel_bias_sigma_mg: [5.0, 5.0, 5.0]  # turn-on accelerometer bias uncertainty (prior), mg
gx2_node:
  ros__parameters:
    port: /dev/ttyUSB0  # serial device
    baudrate: 115200  # serial baud rate
    record: CB  # streamed record: CB accel+rate+mag (C2, C8, CC, D3)
    rate_hz: 0.0  # data rate to program, Hz; 0 keeps the device's own
    frame_id: imu_link  # frame of the IMU
    use_enu_frame: true  # REP-103 FLU / ENU axes (false: the device's FRD / NED)
    linear_acceleration_stddev: 0.02  # m/s^2 (REP-145)
    angular_velocity_stddev: 0.006  # rad/s
    magnetic_field_stddev: 2.0e-07  # T
    orientation_stddev: 0.01  # rad
    time_offset: 0.0  # added to every stamp, s
    timestamp_source: device  # device (timer through a drift filter), device_fixed (timer, offset held from the first sample) or host
    device_time_scale: 1.0  # device seconds per host second (1 for a real unit)
alignment_node:
  ros__parameters:
    min_static_s: 10.0  # shortest static window that gives a result, s
    max_static_s: 60.0  # alignment ends when the window is this long, s
    coarse_s: 5.0  # seconds of rest the coarse alignment averages
    motion_gap_s: 0.25  # brief motion bridged inside a rest, s
    max_gap_s: 0.2  # a longer step between stamps is a gap in the data, s
    position_hold_sigma_m: 0.01  # position hold sigma during alignment, m
    initial_yaw_deg: 0.0  # without a magnetometer: the ENU yaw odom starts with (0: x east), deg
strapdown_node:
  ros__parameters:
    mounting_rpy_deg: [0.0, 0.0, 0.0]  # roll, pitch, yaw of imu_link in base_link (REP-103), deg
    odom_frame_id: odom  # frame of odometry/ins
    base_frame_id: base_link  # child frame of odometry/ins
    publish_tf: true  # broadcast odom_frame_id -> base_frame_id on /tf with each odometry/ins pose (tf2_ros)
    buffer_s: 10.0  # IMU samples kept while waiting for a result, s
    moving_filter_rate_hz: 10.0  # covariance propagation rate while moving (filter_rate_hz applies at rest), Hz
    rest_recovery_s: 1.0  # a rest whose velocity update is refused this long gets the velocity reset, s
    rest_tilt_recovery_s: 2.0  # a rest whose specific force is refused, steadily, this long gets the tilt reset, s
