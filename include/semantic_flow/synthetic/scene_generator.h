#pragma once
// Synthetic KITTI-like image pairs and drives with exact ground truth.
//
// Ground truth is computed from the pixel-centre ray of frame 1: its hit point X (camera-1
// coordinates) on object o is moved by o's apparent motion and projected with K.
//  - flow_occ: every pixel that hits something (not the sky) whose point lies in front of camera
//    2 and projects inside image 2 (as KITTI's occ maps, flows leaving the image are not kept).
//  - flow_noc: those of flow_occ that are also visible in frame 2: the frame-2 ray through the
//    projection hits the same object at the same depth (within 0.1 % + 2 cm).
// The sky is at infinity and has no ground truth in either map (as in KITTI).
//
// Motion convention (as semantic_flow/geometry/epipolar.h): a motion (R, t) maps camera-1 to
// camera-2 coordinates, X2 = R * X1 + t. `ego` is the camera's own motion (that of the static
// background); each object's motion is its apparent rigid motion in camera coordinates (its own
// motion composed with the ego motion). Their fundamental matrices F = K^-T [t]x R K^-1 satisfy
// x2^T F x1 = 0 for every ground-truth correspondence of that object.
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"
#include "semantic_flow/geometry/rigid_motion.h"
#include "semantic_flow/synthetic/photo_textures.h"
#include "semantic_flow/synthetic/scene.h"

namespace semantic_flow {

struct GeneratorOptions {
  // Exposure/gain change between the frames, sensor noise and vignetting. Off: both frames
  // are rendered with the same camera response and no noise (for exact photometric tests).
  bool photometric_changes = true;
  bool antialias = true;
  bool shadows = true;
  double noise_sigma = 1.2;  // sensor noise in grey levels at mid-grey (varies per pair)
  std::shared_ptr<const synthetic::PhotoTextureSet> photos;  // optional photo textures
};

struct ObjectTruth {
  int instance_id = 0;  // as in SyntheticPair::instance
  std::string cls;      // "car", "van", "truck"
  std::string state;    // "moving" or "parked"
  RigidMotion motion;   // apparent motion, camera 1 -> camera 2
  Eigen::Matrix3d F = Eigen::Matrix3d::Zero();
  int pixels = 0;  // pixels of frame 1 showing the object
};

struct SyntheticPair {
  cv::Mat image1, image2;        // CV_8UC3 BGR
  FlowField flow_occ, flow_noc;  // frame 1 -> frame 2
  cv::Mat instance;   // CV_16U frame-1 vehicle ids, 0 = background / sky (stable in a drive)
  cv::Mat instance2;  // CV_16U the same for frame 2
  // CV_8U KITTI obj_map: the instance ids when all are <= 255, otherwise the rank (1..n) of
  // each id among the pair's ids. 0 = background.
  cv::Mat obj_map;
  cv::Mat depth1;     // CV_32F camera-1 depth (z) of the pixel-centre hit, 0 for the sky
  cv::Mat specular1;  // CV_8U 255 where frame 1 shows a mirror-like surface (glass)
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  RigidMotion ego;               // camera 1 -> camera 2
  RigidMotion camera1, camera2;  // camera-to-world poses (world: the drive's frame)
  Eigen::Matrix3d F_background = Eigen::Matrix3d::Zero();
  std::vector<ObjectTruth> objects;  // vehicles visible in frame 1
  uint64_t seed = 0;
  int index = 0;  // pair index (independent pairs) or first frame (drives)
};

struct SyntheticFrame {
  cv::Mat image;     // CV_8UC3 BGR
  cv::Mat instance;  // CV_16U
  RigidMotion camera_to_world;
  int index = 0;
};

// KITTI-like intrinsics for an image size: f = 721.5377 * width / 1242 (both axes), principal
// point scaled from KITTI's (609.5593, 172.854) by width/1242 and height/375.
Eigen::Matrix3d kittiLikeIntrinsics(cv::Size size);

// An independent pair: the scene, its motions and its look depend only on (seed, index).
SyntheticPair generatePair(uint64_t seed, int index, cv::Size size,
                           const GeneratorOptions& options = GeneratorOptions());

// One drive of `frames` consecutive frames through one scene. Frames and pairs are rendered on
// demand; the last rendered frame is cached, so pair(i) after pair(i - 1) renders one frame.
class DriveSequence {
 public:
  DriveSequence(uint64_t seed, int frames, cv::Size size,
                const GeneratorOptions& options = GeneratorOptions());
  ~DriveSequence();
  DriveSequence(const DriveSequence&) = delete;
  DriveSequence& operator=(const DriveSequence&) = delete;

  int frames() const;
  const Eigen::Matrix3d& K() const;
  const synthetic::Scene& scene() const;
  SyntheticFrame frame(int i) const;
  // Frames i and i + 1 with ground truth, 0 <= i < frames() - 1.
  SyntheticPair pair(int i) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Writes a pair in KITTI layout under `dir` (sub-folders are created): image_2/<id>_10.png,
// image_2/<id>_11.png, flow_occ/<id>_10.png, flow_noc/<id>_10.png, obj_map/<id>_10.png,
// instance/<id>_10.png, calib/<id>.txt and motion/<id>.json (see motionJson).
void writeSyntheticPair(const std::string& dir, const std::string& id, const SyntheticPair& pair);

// The JSON document of motion/<id>.json: {"K": [9], "image_size": [w, h], "ego": {"R": [9],
// "t": [3]}, "background": {"F": [9]}, "objects": [{"instance_id", "class", "state", "R", "t",
// "F", "pixels"}], "seed", "index", "convention"}. Matrices are row-major.
std::string motionJson(const SyntheticPair& pair);

}  // namespace semantic_flow
