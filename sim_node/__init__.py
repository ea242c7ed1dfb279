"""The simulator room: the worlds (SDE, DPD) and the ROS node that serves them."""
