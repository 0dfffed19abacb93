# colcon defaults for building from the repository root: `colcon build` puts its output in
# ros2_ws/ (the root's colcon_defaults.yaml is a link to this file; ros2_ws/activate also
# points COLCON_DEFAULTS_FILE here).
"":
  log-base: ros2_ws/log
build:
  base-paths: [src]
  build-base: ros2_ws/build
  install-base: ros2_ws/install
test:
  base-paths: [src]
  build-base: ros2_ws/build
  install-base: ros2_ws/install
test-result:
  test-result-base: ros2_ws/build
