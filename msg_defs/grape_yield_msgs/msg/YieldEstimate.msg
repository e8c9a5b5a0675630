# Per-frame yield figures, SI units; header is the depth image's header.
std_msgs/Header header
# 0-based index of the colour/depth pair in the input.
uint32 frame
uint32 berry_count
# Mean berry radius, metres (NaN when there are no berries).
float32 mean_radius
# Summed berry volume, cubic metres.
float64 volume
# Estimated mass, kilograms.
float64 mass
# Radius histogram: counts[i] berries with edges[i] <= r < edges[i+1], metres.
float32[] radius_histogram_edges
uint32[] radius_histogram_counts
