# A 3-DoF prior of one camera, from registering its image against the satellite raster.
# The mapper turns it into a confidence-weighted prior factor on x, y and yaw.

uint8 KIND_GROUND = 0
uint8 KIND_AERIAL = 1

# stamp: the image's stamp; frame_id: the map frame (ENU at the datum, usually "map").
std_msgs/Header header
# Unique id of the image the prior belongs to ("<vehicle>/<stamp in ns>").
string image_id
# Namespace of the vehicle or drone that took the image.
string vehicle
# KIND_GROUND or KIND_AERIAL.
uint8 kind
# False when the estimator found no confident estimate; x_m..covariance are then undefined.
bool valid
# Why the estimate is not valid (empty when valid).
string reason
# East coordinate of the camera centre in the map frame, metres.
float64 x_m
# North coordinate of the camera centre in the map frame, metres.
float64 y_m
# ENU yaw of the camera's optical axis, counter-clockwise from east, radians in (-pi, pi].
float64 yaw_rad
# Row-major 3x3 covariance of (x_m, y_m, yaw_rad): m^2, m*rad, rad^2.
float64[9] covariance
# Calibrated confidence in [0, 1] that the estimate is inside its 3-sigma ellipse.
float32 confidence
# Number of geometrically verified correspondences behind the estimate (0 for dense methods).
uint32 num_inliers
# Which estimator produced it, e.g. "aerial_homography/sift+nn" or "ground_bev_correlation".
string estimator
# The NavSatFix the estimate started from (nearest the image in time; empty when there was none,
# e.g. a search around the map's last pose): a mapper on another host takes it into its own
# buffer, as for ImageFeatures.fix.
sensor_msgs/NavSatFix[<=1] fix
