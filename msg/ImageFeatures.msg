# Local features of one image, in the image's original pixel coordinates.

# stamp: the image's stamp; frame_id: the camera's optical frame.
std_msgs/Header header
# Unique id of the image ("<vehicle>/<stamp in ns>").
string image_id
# Namespace of the vehicle or drone that took the image.
string vehicle
# Feature preset that produced them, e.g. "disk+lightglue" or "sift+nn".
string extractor
# Size of the original image in pixels.
uint32 image_width
uint32 image_height
# Keypoints as x0, y0, x1, y1, ... in original pixels (pixel centres at integer + 0.5).
float32[] keypoints
# One detection score per keypoint.
float32[] scores
# Number of descriptor components per keypoint; 0 on the mapper's topic (features), which
# carries no descriptors: only the feature_matcher instances' own topic (features/peers) does.
uint32 descriptor_dim
# numpy dtype name of one component: "float32", "float16" or "uint8".
string descriptor_dtype
# Descriptors as a row-major (N x descriptor_dim) array of descriptor_dtype, raw bytes.
uint8[] descriptors
# The image's own sensors as its front end saw them (topics of the vehicle it runs beside): the
# NavSatFix nearest the image in time and the heading (sensor_msgs/Imu) at it; empty when there
# was none. A mapper on another host takes them into its own buffers, so the image keeps its
# GPS and heading when the best-effort sensor topics did not cross (a link outage).
sensor_msgs/NavSatFix[<=1] fix
sensor_msgs/Imu[<=1] heading
