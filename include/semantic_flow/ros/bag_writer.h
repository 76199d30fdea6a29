#pragma once
// Writes a FrameSource (bag_sources.h) into a rosbag: sf_bag's core, kept apart from the tool so
// a test can write and read back a bag.
//
// Per frame: the image (mono8 for grey input, bgr8 for colour), camera_info (K, P = [K | 0],
// D = 0, plumb_bob) when the source is calibrated, the instance ids (mono16) when it has masks,
// and the ground-truth camera pose as one tf2_msgs/TFMessage (fixed_frame -> frame_id, the
// camera-to-world transform) when it has poses. All share the header stamp.
//
// Stamps: frame n of the bag is written at bag time start_time + n / rate (rosbag play's clock).
// A drive's header stamps equal its bag times. Independent pairs must not be chained by a node
// that computes flow between consecutive frames, so every pair's header stamps restart at
// start_time (first frame start_time, second start_time + 1/rate): each new pair is "time going
// back", on which semantic_flow's nodelet (like most image_pipeline nodes) resets its previous
// frame, and the flow of the second frame of pair k to the first of pair k+1 is never computed.
#include <cstdint>
#include <functional>
#include <map>
#include <string>

#include <ros/time.h>

#include "semantic_flow/ros/bag_sources.h"

namespace semantic_flow {

enum class BagCompression { kNone, kLz4, kBz2 };
// "none", "lz4" or "bz2"; throws semantic_flow::Error otherwise.
BagCompression parseBagCompression(const std::string& text);

struct BagOptions {
  std::string image_topic = "/camera/image_raw";
  std::string camera_info_topic = "/camera/camera_info";
  std::string instances_topic = "/camera/instances";
  std::string tf_topic = "/tf";
  std::string frame_id = "camera";    // the camera's tf frame and the messages' header.frame_id
  std::string fixed_frame = "world";  // tf parent of the camera poses
  double rate = 10.0;                 // frames per second
  ros::Time start_time = ros::Time(1000000000, 0);  // the first frame's stamp
  int start = 0;      // first item of the source written (frame of a drive, pair of a pair folder)
  int count = -1;     // items written; -1 = up to the end
  bool masks = true;  // write instance masks when the source has them
  bool camera_info = true;  // write camera_info when the source is calibrated
  bool tf = true;           // write poses as tf when the source has them
  BagCompression compression = BagCompression::kNone;
  bool overwrite = false;  // replace an existing file at the output path
};

struct BagSummary {
  int items = 0;                        // frames of a drive, pairs of a pair folder
  int frames = 0;                       // images written
  std::map<std::string, int> messages;  // per topic
  ros::Time first_stamp, last_stamp;    // bag times of the first and last frame
  double write_seconds = 0;
  std::uintmax_t bytes = 0;
};

// Header stamp and bag time of the frame at `index_in_item` of an item (0 for a drive's frames,
// 0 / 1 for a pair's), the `frame_number`-th frame written (see the stamps rule above).
struct FrameTimes {
  ros::Time header;
  ros::Time bag;
};
FrameTimes frameTimes(SourceKind kind, int frame_number, int index_in_item,
                      const BagOptions& options);

// Writes items [start, start + count) of `source` to `path` (via "<path>.active", renamed when
// complete, removed on failure, so a failed run leaves no half bag). `progress(done, total)` is
// called after each item. Throws semantic_flow::Error on invalid options (rate, range, topic or
// frame names), an existing file without overwrite, a missing output folder, a source error or a
// rosbag error.
BagSummary writeBag(const FrameSource& source, const std::string& path, const BagOptions& options,
                    const std::function<void(int, int)>& progress = {});

}  // namespace semantic_flow
