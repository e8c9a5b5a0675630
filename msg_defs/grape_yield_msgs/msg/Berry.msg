# One berry as a sphere, in the frame of the array's header (the depth optical frame).
uint8 SOURCE_YOLO=0
uint8 SOURCE_PEAK=1
uint8 SOURCE_FUSED=2

uint32 id
# Sphere centre, metres.
geometry_msgs/Point centre
# Model radius, metres.
float64 radius
# Radius from circle fitting on the colour image, metres; NaN where none.
float64 radius_rgb
# Centre in the full-resolution colour image, pixels.
float64 u
float64 v
# Confidence that this is a berry, 0..1.
float64 score
# SOURCE_YOLO, SOURCE_PEAK or SOURCE_FUSED.
uint8 source
# Where the radius came from: colour, hough, depth, grown, bunch or prior.
string size_source
