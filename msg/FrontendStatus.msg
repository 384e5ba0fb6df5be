# Periodic status of the feature_matcher node.

# stamp: when the status was made.
std_msgs/Header header
# Feature preset in use.
string preset
# Frames received, processed, dropped because the queue was full, rejected as bad input.
uint32 frames_received
uint32 frames_processed
uint32 frames_dropped
uint32 frames_rejected
# Fixes and camera infos rejected as bad input.
uint32 inputs_rejected
# Frames waiting in the queue now, and its capacity.
uint32 queue_depth
uint32 queue_capacity
# Drop policy: "drop_oldest" or "drop_newest".
string drop_policy
# Median processing time per frame over the last window, seconds.
float64 median_frame_s
