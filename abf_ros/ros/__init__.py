"""The ROS 2 side of the core: network settings, QoS profiles, message conversion, parameters, recorder node.

Only this package and the ``*/node.py`` modules import rclpy. Import ``abf_ros.ros.network`` and call
``configure_network()`` before ``rclpy.init``: it is what keeps every packet on loopback.
"""
