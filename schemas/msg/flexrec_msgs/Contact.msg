# Contact between the end effector's stick and the object, as the robot PC estimates it.
std_msgs/Header header
bool in_contact
# Contact point, in header.frame_id.
geometry_msgs/Point point
# Unit surface normal at the contact point, pointing out of the object.
geometry_msgs/Vector3 normal
# Magnitude of the contact force along the normal, N.
float64 normal_force_n
