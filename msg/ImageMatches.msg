# Matches between the features of two images, with their geometric verification.

uint8 GEOMETRY_NONE = 0
uint8 GEOMETRY_HOMOGRAPHY = 1
uint8 GEOMETRY_ESSENTIAL = 2
uint8 GEOMETRY_FUNDAMENTAL = 3

# stamp: the stamp of image b (the newer one).
std_msgs/Header header
# Ids of the two images, as in their ImageFeatures.
string image_id_a
string image_id_b
# Matcher that produced them, e.g. "lightglue" or "nn-ratio".
string matcher
# Indices into the keypoints of image a and b; equal lengths.
uint32[] indices_a
uint32[] indices_b
# Matcher score per match (higher is better).
float32[] scores
# True where the match is an inlier of the verified two-view geometry.
bool[] inliers
# Number of true entries in inliers.
uint32 num_inliers
# Which two-view geometry verified the matches (one of GEOMETRY_*).
uint8 geometry_type
# Row-major 3x3 matrix of that geometry mapping a to b (H, E or F); zeros for NONE.
float64[9] geometry
