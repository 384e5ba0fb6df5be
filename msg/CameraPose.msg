# A localized camera, in the map frame, with how it was localized.

uint8 MODE_REGISTERED = 0
uint8 MODE_PRIOR_ONLY = 1
uint8 MODE_LOCALIZED = 2

# stamp: the image's stamp; frame_id: the map frame.
std_msgs/Header header
# Unique id of the image ("<vehicle>/<stamp in ns>").
string image_id
# Namespace of the vehicle or drone.
string vehicle
# CrossViewPrior.KIND_GROUND or KIND_AERIAL.
uint8 kind
# MODE_REGISTERED: tied into the map by reprojection factors;
# MODE_PRIOR_ONLY: placed from its priors alone (larger covariance);
# MODE_LOCALIZED: a revisit of a place the map already holds, posed by PnP against the map
# (num_observations inliers) without joining it; it follows the registered image it revisits.
uint8 mode
# Pose of the camera optical frame in the map frame; covariance in ROS order
# (x, y, z, rot x, rot y, rot z) about the map axes, from the optimizer's marginals; -1 on the
# diagonal where the optimizer could not give one (unknown, as in sensor_msgs).
geometry_msgs/PoseWithCovariance pose
# Number of landmarks observed by the camera (0 for MODE_PRIOR_ONLY; PnP inliers for
# MODE_LOCALIZED).
uint32 num_observations
