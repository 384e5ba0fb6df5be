# Periodic status of the mapper.

# stamp: when the status was made.
std_msgs/Header header
# Images received, registered by reprojection, placed from priors only, rejected, waiting.
uint32 images_received
uint32 images_registered
uint32 images_prior_only
# Revisits localized against the map without joining it (bounded memory on revisits).
uint32 images_localized
uint32 images_rejected
uint32 images_waiting
# Landmarks in the map.
uint32 landmarks
# Mean reprojection error of all observations, pixels (NaN before the first map).
float64 mean_reprojection_error_px
# Wall time of the last optimizer update, seconds.
float64 last_update_s
# True when the map is final for its input: nothing deferred for iSAM2, no variable held
# for the idle relinearization, no input queued (a step without new input changes nothing;
# e.g. after a bag's end, the poses then published are the last ones).
bool settled
# Seconds from an image's features reaching the mapper to its first published pose, median and
# 95th percentile over the newest 500 posed images (NaN before the first). /diagnostics also
# gives them counted from the image stamps.
float64 latency_p50_s
float64 latency_p95_s
# Inputs dropped as bad (features, matches, priors, fixes), and unexpected internal errors
# (each logged with its traceback, once per kind); both stay 0 on clean data.
uint32 inputs_rejected
uint32 errors
# The newest internal error, empty when none.
string last_error
# One word: "waiting", "initializing", "mapping", "degraded" or "not_built".
string state
# Human-readable detail of the state.
string message
