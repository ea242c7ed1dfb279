# What the coils are doing at one instant: the currents a driver sets and the field they make.
# header.stamp: the sample time; header.frame_id: the frame of the field vectors (the capillary frame).
std_msgs/Header header
# Coil names, in the order of the arrays below.
string[] coil_names
# Current set points, amperes (within the per-coil current and slew limits).
float64[] currents
# Per-coil current limits, amperes.
float64[] current_limits
# The field asked of the coils (command times the safety envelope), tesla.
geometry_msgs/Vector3 field_commanded
# The field the currents produce at the workspace centre (actuation matrix times currents), tesla.
geometry_msgs/Vector3 field_actual
# Share of field_commanded delivered along its direction: 1 unless a current or slew limit bound.
float64 scale
# Driver state: ACTIVE, RAMPING_DOWN, IDLE, DISABLED or ESTOP.
string state
