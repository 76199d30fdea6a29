#pragma once
// Where sf_bag's frames come from: a recorded drive in KITTI odometry layout, independent pairs
// in KITTI flow layout, or a synthetic drive generated on the spot. Frames are loaded one item at
// a time, so a long drive never sits in memory. This header is ROS-free; bag_writer.h turns the
// frames into messages.
//
// Drive folder (KITTI odometry, also what `sf_scenes --sequence` writes to OUT/sequence/):
//   image_0/NNNNNN.png (grey) or image_2/NNNNNN.png (colour)   the frames, sorted by number
//   calib.txt     projection matrices; the camera's own line "P<c>: 12 numbers", else the first
//                 line (labelled "P0:" or unlabelled, as in KITTI and sf_scenes)
//   poses.txt     optional: line n = camera-0-to-world 3x4 pose of frame n (KITTI convention)
//   instance/NNNNNN.png  optional 16-bit instance ids per frame (sf_scenes writes them)
// Pair folder (KITTI flow layout, kitti_layout.h): image_2/<id>_10.png + <id>_11.png, optional
//   instance/<id>_10.png (or 8-bit obj_map/<id>_10.png) for the first frame, calib/<id>.txt.
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/geometry/rigid_motion.h"

namespace semantic_flow {

struct SourceFrame {
  std::string name;   // for messages: the image's path, or "synthetic frame 12"
  cv::Mat image;      // CV_8UC1 (grey) or CV_8UC3 (BGR)
  cv::Mat instances;  // CV_16U ids, 0 = background, the image's size; empty when none
  bool has_calibration = false;
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();  // valid when has_calibration
  // Ground-truth pose of this camera (camera-to-world), when the source knows it. World: that of
  // poses.txt (KITTI: camera 0 at the sequence's first frame); synthetic: the first frame's camera.
  std::optional<RigidMotion> camera_to_world;
};

enum class SourceKind {
  kDrive,  // one item per frame, consecutive frames of one drive
  kPairs,  // one item per pair (two frames); neighbouring pairs are unrelated
};

struct SourceInfo {
  SourceKind kind = SourceKind::kDrive;
  int items = 0;  // frames of a drive, pairs of a pair folder
  bool masks = false;
  bool poses = false;
  bool calibration = false;
  std::string description;  // one line for the tool's summary
};

class FrameSource {
 public:
  virtual ~FrameSource() = default;
  virtual const SourceInfo& info() const = 0;
  // The frames of item 0 <= i < info().items: one for a drive, two for a pair. Throws
  // semantic_flow::Error with a message naming the file on unreadable or inconsistent input
  // (an image that does not decode, a mask of another size, a frame of another size or
  // colour than the drive's first one).
  virtual std::vector<SourceFrame> load(int item) const = 0;
};

struct SourceOptions {
  int camera = -1;          // drive folders: 0 (image_0) or 2 (image_2); -1 = image_0, else image_2
  bool masks = true;        // false: ignore instance masks even when present
  bool calibration = true;  // false: ignore calibration (pair folders with calib/ for some pairs)
  bool poses = true;        // false: ignore poses.txt
};

// A KITTI odometry folder. Throws semantic_flow::Error on a missing folder, no frames,
// a missing or malformed calib.txt, a malformed poses.txt or one with fewer poses than the
// highest frame number needs, or an instance/ folder lacking a frame's mask.
std::unique_ptr<FrameSource> openDriveFolder(const std::string& dir,
                                             const SourceOptions& options = SourceOptions());
// A KITTI flow-layout folder of pairs. Throws on a missing folder, no pairs, a malformed calib
// file, or calib/ covering only some pairs (the node would keep a stale K for the others; pass
// options.calibration = false to write no camera_info at all).
std::unique_ptr<FrameSource> openPairFolder(const std::string& dir,
                                            const SourceOptions& options = SourceOptions());
// Picks the layout: DIR/calib.txt with image_0/ or image_2/ -> drive; else DIR/sequence/ with
// them (the root of `sf_scenes --sequence`) -> that drive; else pairs.
std::unique_ptr<FrameSource> openFolder(const std::string& dir,
                                        const SourceOptions& options = SourceOptions());
// A synthetic drive (DriveSequence) with masks and poses relative to its first camera.
std::unique_ptr<FrameSource> makeSyntheticDrive(uint64_t seed, int frames, cv::Size size,
                                                const SourceOptions& options = SourceOptions());

// The calibration line of `camera` in a KITTI odometry calib.txt (see the folder layout above).
// Throws on a missing file, no such line, or a line that is not a valid pinhole projection.
Eigen::Matrix<double, 3, 4> readDriveProjection(const std::string& calib_path, int camera);

}  // namespace semantic_flow
