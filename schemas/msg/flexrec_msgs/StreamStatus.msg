# Per-stream delivery accounting, written by the recorder every second and at the end.
std_msgs/Header header
StreamCounters[] streams
# One entry per remote host of a session across hosts (empty on one host; absent in files
# written before it was added, which flexrec reads as empty).
LinkCounters[] links
