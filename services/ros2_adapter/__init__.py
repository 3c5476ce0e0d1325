"""Go2 / ROS 2 adapters: CDR codecs (``cdr``) and LiDAR-to-odom frame handling (``frames``).

Pure modules with no Zenoh: the service shells feed them the raw CDR payloads that
zenoh-bridge-ros2dds routes (see deploy/go2/).
"""
