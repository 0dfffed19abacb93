"""gx2_driver: the MicroStrain 3DM-GX2 protocol, serial device, emulator and ROS 2 node."""
