# Per-stream delivery accounting, written by the recorder every second and at the end.
std_msgs/Header header
StreamCounters[] streams
