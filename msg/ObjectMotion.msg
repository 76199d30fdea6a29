# The epipolar geometry of one rigidly moving part of the scene between two frames.
# instance_id 0 is the static background (moved only by the ego-car).
uint16 instance_id
# Fundamental matrix, row-major, x_current^T F x_previous = 0 in pixel coordinates of the
# published flow image (the previous frame's pixels).
float64[9] F
uint32 inlier_count
uint32 match_count
# Root-mean-square epipolar distance of the inliers, input-image pixels.
float32 residual_px
# One of STATUS_* below.
uint8 status
uint8 STATUS_OK = 0
uint8 STATUS_FALLBACK = 1   # too few confident matches or a bad fit: network matches used
uint8 STATUS_DEGENERATE = 2 # no translation (pure rotation / standing still): no epipole
uint8 STATUS_FAILED = 3
string status_text
# Epipole in the current image (pixels); epipole_at_infinity when its homogeneous w ~ 0.
float64 epipole_x
float64 epipole_y
bool epipole_at_infinity
# Pixels of this object in the previous frame's mask.
uint32 pixel_count
