# A triangle mesh in header.frame_id, metres. Deformed meshes keep their template's triangles.
std_msgs/Header header
geometry_msgs/Point[] vertices
# Three vertex indices per triangle, counter-clockwise seen from outside.
uint32[] triangles
# Optional per-vertex colours, three bytes (r, g, b) per vertex; empty when absent.
uint8[] vertex_colors
