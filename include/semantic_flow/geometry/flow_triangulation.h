#pragma once
// The scene in 3D from dense flow and per-part epipolar geometry (issue 7: the point cloud).
//
// Motion. Each rigid part (the background = instance 0, each instance with its own F) has
// E = K^T F K (essentialFromFundamental), whose four decompositions (R, t), |t| = 1, come from
// cv::decomposeEssentialMat; the one that puts most of a sample of the part's flow
// correspondences in front of both cameras is the part's motion X2 = R X1 + t (cheirality;
// motionFromFundamental).
//
// Points. Pixel p of frame 1 with flow u gives the rays d1 = K^-1 p from camera 1's centre and
// d2 = R^T K^-1 (p + u) from camera 2's centre c2 = -R^T t (camera-1 coordinates); the point is
// the midpoint of their closest points (exact for exact flow, the usual choice for noisy flow:
// its error is symmetric in the two views). Coordinates are camera 1's (x right, y down, z
// forward), in units of |t| = 1 unless the part's translation norm is given (metric).
//
// Rejected pixels (counted per reason): behind either camera, within min_epipole_distance_px
// of the part's image-1 epipole or with rays closer than min_parallax_deg to parallel (depth
// ill-conditioned), farther than max_epipolar_error_px from their epipolar line (flow that does
// not follow the part's geometry, e.g. interpolated across a boundary), farther than max_depth.
//
// Objects. An object's own F fixes its motion and depth only up to its own scale. It is put at
// a plausible scale where it touches the road: the columns of its mask whose lowest pixel lies
// within contact_height_fraction of the object's height of its lowest row (the wheels: a
// bumper or sill higher up has road *under* it, farther away), and the background just below
// those pixels (up to contact_band_px rows, instance 0 only). The scale is the median over
// those columns of the background depth below divided by the object's unit-scale depth at its
// lowest pixel (one of the bottom three that triangulates). On the generator's exact geometry
// (621x188, 6 pairs, 31 objects placed) the median object depth error is 1.2 %, 7.8 % at the
// 90th percentile; with every column instead of the lowest ones it was 11 % (objects too far).
// An object with fewer than min_contact_columns such columns (cut by the image border,
// standing on another object, its bottom ill-conditioned, no background depth below) is left
// out with that reason, as are objects without usable geometry (zero F, no cheirality).
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"
#include "semantic_flow/geometry/rigid_motion.h"

namespace semantic_flow {

// One rigid part of the scene, as the pipeline reports it (ObjectReport).
struct RigidPartGeometry {
  int instance_id = 0;                          // 0 = background
  Eigen::Matrix3d F = Eigen::Matrix3d::Zero();  // x2^T F x1 = 0; zero = no usable geometry
  // |t| of the part's motion when known (e.g. the ego translation from tf for the background):
  // its points are then metric. 0 = unknown: the background gets |t| = 1, an object the scale
  // of its road contact (relative to the background, hence metric when the background is).
  double translation_norm = 0;
};

struct MotionFromFlow {
  bool ok = false;
  std::string reason;  // why not, when !ok
  RigidMotion motion;  // X2 = R X1 + t, |t| = 1
  int samples = 0;     // correspondences tested for the cheirality
  int in_front = 0;    // of those, in front of both cameras for `motion`
};

// The motion of F's part from the cheirality of up to max_samples flow correspondences of
// `region` (CV_8U != 0, image-sized; empty = every pixel; flow invalid pixels skipped). Not ok
// for a zero F, fewer than 8 usable samples, or when no decomposition has more than half the
// samples in front of both cameras. Throws Error on mismatched sizes or a singular K.
MotionFromFlow motionFromFundamental(const Eigen::Matrix3d& F, const Eigen::Matrix3d& K,
                                     const FlowField& flow, const cv::Mat& region = cv::Mat(),
                                     int max_samples = 2000);

// The point of pixel p with flow u for `motion` (midpoint of the two rays, camera-1
// coordinates, units of |motion.t|). Returns false (X untouched) for parallel rays. *parallax_deg
// (optional) gets the angle between the rays.
bool triangulateMidpoint(const RigidMotion& motion, const Eigen::Matrix3d& K_inv,
                         const Eigen::Vector2d& p, const Eigen::Vector2d& u, Eigen::Vector3d* X,
                         double* parallax_deg = nullptr);

struct TriangulationOptions {
  int stride = 1;  // points on every stride-th pixel in x and y
  double min_epipole_distance_px = 10.0;
  double min_parallax_deg = 0.05;  // ~0.6 px of flow along the line at f = 720
  double max_epipolar_error_px = 2.0;
  double max_depth = 80.0;  // in the output's units (|t| = 1, or metres when metric)
  // Objects: the road-contact scale (see the header comment).
  bool place_objects = true;
  int contact_band_px = 4;
  double contact_height_fraction = 0.05;
  int min_contact_columns = 3;
  int motion_samples = 2000;  // correspondences per part for the cheirality test
};

struct ScenePoint {
  Eigen::Vector3f X = Eigen::Vector3f::Zero();  // camera-1 coordinates
  int u = 0, v = 0;                             // its pixel in frame 1
  int instance_id = 0;
};

struct PartTriangulation {
  int instance_id = 0;
  bool included = false;
  std::string reason;       // how it was scaled, or why it was left out
  bool has_motion = false;  // the cheirality test gave a motion (also for parts left out)
  RigidMotion motion;       // the part's motion with |t| = scale (|t| = 1 when left out)
  double scale = 0;         // |t| applied: given, 1 (background, unknown), or the contact's
  bool metric = false;
  int points = 0;
  int contact_columns = 0;  // objects: columns that gave the road-contact scale
  struct {
    int behind = 0, near_epipole = 0, low_parallax = 0, off_epipolar = 0, too_far = 0;
  } rejected;
};

struct SceneTriangulation {
  std::vector<ScenePoint> points;
  std::vector<PartTriangulation> parts;  // in the order of the given parts
  cv::Mat depth;                         // CV_32F z per pixel of the stride grid, NaN elsewhere
};

// flow: frame 1 -> frame 2 (CV_32FC2 + valid). instances: CV_16U (or CV_8U) ids of frame 1,
// image-sized, or empty (everything background). parts: the background (id 0) should come
// first -- objects are scaled from its depths; a part missing from the list is not
// triangulated. Throws Error on mismatched sizes / types or bad options.
SceneTriangulation triangulateScene(const FlowField& flow, const cv::Mat& instances,
                                    const std::vector<RigidPartGeometry>& parts,
                                    const Eigen::Matrix3d& K,
                                    const TriangulationOptions& options = {});

}  // namespace semantic_flow
