# Named scalar values of one instant, e.g. the outputs of a replay plugin.
std_msgs/Header header
# One name per value, e.g. stiffness_n_per_m (the unit in the name).
string[] names
float64[] values
