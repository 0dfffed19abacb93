"""inalign_core: ROS-free numerics for IMU alignment and strapdown navigation."""
