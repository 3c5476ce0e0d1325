"""Go2 / ROS 2 adapter: LiDAR-to-odom frame handling (``frames``) and the service (``service``).

The raw CDR payloads that zenoh-bridge-ros2dds routes (see deploy/go2/) are decoded with
``shared.schemas.cdr``, which odom_bridge and the sim's bridge mode use as well; the keys are
``shared.schemas.keys.ros_key`` and the LiDAR mount ``shared.sensor_mount``.
"""
