# One paired colour + depth capture as the ingest node assembled it: what every stage node consumes.
# header: the depth image's (its stamp; frame id the depth optical frame).
std_msgs/Header header
# 0-based index of the pair in the input (bag order; arrival order live).
uint32 index
# Sensor profile: note10 or azure_kinect.
string profile
# Depth, 32FC1 metres, NaN = invalid.
sensor_msgs/Image depth
# Confidence 0..1 (32FC1); width 0 where the sensor gives none.
sensor_msgs/Image confidence
# Active IR (mono16 or 32FC1); width 0 where none.
sensor_msgs/Image ir
# Colour, either compressed (format not empty) or raw bgr8 (width not 0); header: the colour image's.
sensor_msgs/CompressedImage color_compressed
sensor_msgs/Image color
# The two cameras and the depth -> colour extrinsics, X_c = R X_d + T (row-major R, T in metres).
sensor_msgs/CameraInfo color_info
sensor_msgs/CameraInfo depth_info
float64[9] r
float64[3] t
# Reprojection error of the calibration, pixels; NaN where it was not estimated.
float64 rms_px
# Where the frame came from (bag path or node name), and the input encodings.
string source
string depth_encoding
string color_encoding
# The GPS fix nearest the capture; empty where none.
sensor_msgs/NavSatFix[] fix
# The accelerometer/gyro sample nearest the capture; empty where none.
sensor_msgs/Imu[] imu
