"""abf-ros: closed-loop magnetic navigation of an artificial bacterial flagellum (ABF) in capillaries.

The core package holds what every room shares: units, errors, configuration, geometry and flow data,
recording. It never imports rclpy; only ``abf_ros.ros`` and the node modules do.
"""

__version__ = "0.1.0"
