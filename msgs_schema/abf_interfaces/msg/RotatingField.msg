# A rotating magnetic field, as a coil driver takes it:
#   B(t) = magnitude * R_x(axis) * (0, cos(phi(t)), sin(phi(t))),  phi(t) = phase + 2 pi frequency (t - reference_time)
# R_x(axis) rotates e_x onto axis about e_x x axis; B rotates right-handedly about axis, and an ABF swims along it.
# header.stamp: the control step this command answers (the pose stamp it was computed from).
# header.frame_id: the frame of axis (the capillary frame).
std_msgs/Header header
# Unit rotation axis = swimming direction p (dimensionless, |axis| = 1).
geometry_msgs/Vector3 axis
# Rotation frequency f in Hz (omega = 2 pi f).
float64 frequency
# Field magnitude B in tesla; 0 switches the field off.
float64 magnitude
# Time t0 on the simulation clock at which the rotation phase equals `phase`.
builtin_interfaces/Time reference_time
# Rotation phase at reference_time, radians (lets a new axis continue the old phase).
float64 phase
# False when the driver holds the field off (disabled, watchdog, emergency stop).
bool enabled
# True when this command answers the direction stamped like it; false for the driver's own updates (watchdog
# ramps, state changes), which a lockstep simulator must not take as the answer to its pose.
bool answer
