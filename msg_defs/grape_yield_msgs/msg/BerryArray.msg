# The berries of one frame; header is the depth image's header (depth optical frame).
std_msgs/Header header
Berry[] berries
