# One decoded SMPTE 12M linear timecode frame.
# header.stamp: host clock of the reader at the frame's first edge; header.frame_id: the LTC source.
std_msgs/Header header
uint8 hours
uint8 minutes
uint8 seconds
uint8 frames
# Nominal frame rate in frames per second: 24, 25, 29.97 or 30.
float64 rate
bool drop_frame
bool color_frame
# The eight 4-bit user-bit groups, group 1 in the least significant nibble.
uint32 user_bits
# Host clock at the frame's first edge, ns.
int64 host_time_ns
# Audio sample index of the frame's first edge (sub-sample).
float64 sample_position
uint32 sample_rate
