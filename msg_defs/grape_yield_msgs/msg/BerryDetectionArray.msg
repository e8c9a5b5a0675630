# The detections of one colour frame; header is the colour image's header.
std_msgs/Header header
# Size of the image the boxes refer to, pixels.
uint32 image_width
uint32 image_height
BerryDetection[] detections
