# The end (or start) of an episode of the closed loop.
# header.stamp: simulation time of the event.
std_msgs/Header header
# Episode counter, from 0.
uint32 episode
# One of: "started", "reached", "timed_out", "aborted".
string outcome
# Time from the episode's start to the event, seconds of simulation time.
float64 elapsed
# Distance from the ABF to the target at the event, metres.
float64 distance_to_target
# Number of control steps taken.
uint32 steps
# Why the run stopped, when outcome is "aborted" (a silent node, Ctrl-C, a recording that cannot be written).
string reason
