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
# Running totals since the yield node started (zero offline, where summary.json holds them): frames
# seen, and berries, volume (m^3) and mass (kg) counting each berry once (frames that show one bunch
# count its berries once; views.* parameters).
uint32 frames_total
uint32 berry_count_total
float64 volume_total
float64 mass_total
