# Per-object motion for one processed pair of frames. header.stamp = previous_stamp and
# header.frame_id = the camera's optical frame, matching the published flow image.
std_msgs/Header header
time previous_stamp
time current_stamp
# objects[0] is the background (instance_id 0), then one entry per instance of the previous
# frame's mask.
ObjectMotion[] objects
