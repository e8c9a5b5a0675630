"""Reading frames from rosbag2 MCAP bags by sensor profile, and writing bags."""
