#pragma once
// The one entry point of semantic_flow: the nodelet, the sf_* tools and the tests all call
// FlowPipeline. It takes two frames, the instance masks of the first and (optionally) the
// intrinsics, and returns dense flow with per-pixel confidence and source, per-object epipolar
// geometry (the background is object 0) and per-stage timings:
//   1. features of both frames (the siamese network, or census as a classical baseline),
//   2. top-K matching + the paper's cost aggregation + the 60 % confidence selection,
//   3. the background: F from SIFT outside the masks, SGM over vz-ratios, extrapolation,
//      slanted planes (background_flow.h),
//   4. every instance: F from its confident matches (or the background's F where that explains
//      them as well), SGM along its epipolar lines (scale-adaptive costs), left-right check, or
//      the network's matches as fallback (object_flow.h),
//   5. EpicFlow interpolation of each object's holes from its own matches (so motion does not
//      leak across the mask border), a global fill of what is left, and one variational step.
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/background/background_flow.h"
#include "semantic_flow/flow_field.h"
#include "semantic_flow/flow_source.h"
#include "semantic_flow/geometry/rigid_motion.h"
#include "semantic_flow/interpolation/dense_interpolation.h"
#include "semantic_flow/matcher/cost_aggregation.h"
#include "semantic_flow/matcher/feature_extractor.h"
#include "semantic_flow/matcher/topk_matches.h"
#include "semantic_flow/sgm/object_flow.h"

namespace semantic_flow {

enum class Descriptor { kNetwork, kCensus };

// Which objects get their planes' rows raised to the envelope (interpolation/row_envelope.h).
enum class ObjectRowEnvelope {
  kOff,          // "planes": the planes as they are
  kBackgroundF,  // "static": the objects that move with the background's F
  kAll,          // "all": every object with planes
};
const char* toString(ObjectRowEnvelope e);
ObjectRowEnvelope parseObjectRowEnvelope(const std::string& s);  // planes|static|all, throws Error

struct PipelineOptions {
  Descriptor descriptor = Descriptor::kNetwork;
  std::string model_path;  // the network's weights (models/*.sfnet); required for kNetwork
  FeaturePrecision precision = FeaturePrecision::kInt8;
  // The pipeline runs at this scale of the input (masks nearest-neighbour, K scaled) and
  // returns flow at the input size. 1 = the paper's full resolution.
  double processing_scale = 1.0;
  // Matching (paper section 3.3): K = 30 over a 400x200 window at 1242 px (scaled with width),
  // 4 iterations of 5x5 aggregation, 60 % of the pixels confident.
  TopKSearchOptions topk;
  AggregationOptions aggregation;
  double confident_fraction = 0.6;
  // Outside the (dilated) instance masks, matches are computed on this grid only; 1 = every
  // pixel as in the paper (the background's own costs are computed densely by its SGM stage).
  int match_stride = 4;
  // Masks: > 0 erodes, < 0 dilates every instance by that many pixels before use.
  int mask_erosion_px = 0;
  ObjectFlowOptions object;
  // The objects' SGM directions, replacing object.sgm.paths: 4 (the paper's, as the background)
  // or 8 (with the diagonals); 0 = by the processing scale, 4 below full resolution and 8 at it,
  // the better of the two at each scale measured (sf_run, Fl-fg occ, 4 against 8 paths; at
  // --scale 0.5: validation seed 2002 24 pairs 14.17 / 15.21, seed 3003 12 pairs 18.80 / 19.58,
  // then the test sets seed 4242 12 pairs 20.15 / 21.30 and the 1242x375 drive 15.93 / 16.73;
  // at --scale 1: seed 2002 14.41 / 12.86, the drive 18.65 / 17.51). Fl-bg moves by 0.01 at
  // most, and the paths cost little time (the objects' time is in their cost volumes).
  int object_sgm_paths = 0;
  // Scale-adaptive costs for the objects (buildEpipolarCostVolume; not in the paper): features
  // of both frames are also computed on copies shrunk by these factors when the pair has
  // instances. Empty = the plain costs.
  std::vector<double> object_scales = {1.15, 1.32, 1.52};
  // With copies: the objects run under each rule (EpipolarCostOptions::
  // alternative_level_exponent: 0 = each label on the copy nearest to its expansion e only,
  // a > 0 = the better of the copies nearest to e and to e^a), and each object keeps the flow
  // whose census cost against image 2 is lowest (flow_selection.h; not in the paper). One rule
  // (or none) = a single run, as before. The rules share the F fit, the searches and the scores
  // (estimateObjectFlows): three cost about 1.7 times one. These replace object.cost's own
  // alternative_level_exponent, which the pipeline does not read.
  std::vector<double> object_scale_rules = {0.0, 0.5, 2.0};
  // Objects whose labels are delta-scaled (sgm/object_flow.h) go through the background's
  // slanted-plane stage over their mask (slantedPlaneFlow, with background.planes' options, its
  // smoothness unscaled: see FlowPipeline::run) instead of the EpicFlow fill of their holes: a
  // rigid object is piecewise planar too.
  bool object_planes = true;
  // ... and each row of an object's planes is raised to its envelope (interpolation/
  // row_envelope.h: a vehicle's horizontal sections are convex, so a window that mirrors the
  // far street, a valley in its vz-ratios, is bridged by the body on either side). By default
  // only on the objects that take the background's F: their lines come from thousands of SIFT
  // matches, so their vz-ratios have the affine structure the argument needs, and they are the
  // parked cars whose side windows face the camera. Validation (sf_run --scale 0.5, Fl-fg occ,
  // seed 2002 24 pairs / seed 3003 12 pairs): off 18.24 / 23.15, all 17.50 / 20.52, static
  // 16.79 / 20.54 (moving cars on their own F lost 13.9 -> 19.2 % with all).
  ObjectRowEnvelope object_row_envelope = ObjectRowEnvelope::kBackgroundF;
  // The objects' RANSAC inlier threshold (object.fundamental, in processing pixels) is raised to
  // at least this many pixels of the input images: measured with sf_object_bench, 2 input px is
  // best at both half resolution (1 px there; 2 px there was worse) and full resolution (2 px
  // there; 1 px let most near objects fail their fit). 0 = use object.fundamental as given.
  double object_min_threshold_input_px = 2.0;
  BackgroundFlowOptions background;
  // With processing_scale < 1, the background's SIFT matches (its F and E) come from the input
  // images rather than the reduced ones (SiftSource in background_flow.h).
  bool sift_at_input_resolution = true;
  // With processing_scale < 1 and instance masks, the flow returns to the input size by
  // upsampleWithinLabels (interpolation/label_upsampling.h): each input pixel interpolates only
  // the processed pixels of its own object (its input-resolution mask, after mask_erosion_px
  // scaled to it) or of the background. false: a plain bilinear resize.
  bool upsample_within_labels = true;
  InterpolationOptions interpolation;
};

struct ObjectReport {
  int instance_id = 0;  // 0 = background
  std::string status;   // "ok", "fallback", "degenerate", "failed", "empty"
  std::string status_text;
  Eigen::Matrix3d F = Eigen::Matrix3d::Zero();  // x2^T F x1 = 0 at the input resolution
  int inliers = 0;
  int matches = 0;
  double residual_px = 0;  // RMS epipolar distance of the inliers (input resolution)
  Eigen::Vector2d epipole = Eigen::Vector2d::Zero();
  bool epipole_at_infinity = true;
  int pixels = 0;
  double seconds = 0;
};

// Wall seconds per stage. `features` covers the frames' network features, SIFT keypoints and
// shrunk copies (computed side by side); `objects` runs beside the background's SGM,
// extrapolation and planes, so the two overlap and the stages add up to more than `total`.
struct StageTimings {
  double features = 0, matching = 0, background = 0, objects = 0, interpolation = 0, total = 0;
  BackgroundTimings background_parts;  // the background's steps (within `background`)
};

struct PipelineResult {
  FlowField flow;      // CV_32FC2 at the input size; valid where defined (dense in practice)
  cv::Mat confidence;  // CV_32F in [0, 1]: the aggregated matching probability of the best label
  cv::Mat source;      // CV_8U FlowSource
  // CV_16U: the part whose stage gave each pixel its flow -- the object's instance id (its mask
  // after PipelineOptions::mask_erosion_px), 0 = the background. With `source` it says where a
  // pixel's flow came from (object 7, its fallback matches; the background, interpolated; ...).
  cv::Mat source_instance;
  std::vector<ObjectReport> objects;  // [0] = background, then the instances by id
  StageTimings seconds;
  EgoPriorUse ego_prior = EgoPriorUse::kNone;  // what the background made of FramePair::ego_prior
  // The instances' semi-dense flow before any interpolation or refinement (SGM after the
  // left-right check, or the fallback matches), at the input size (nearest-neighbour from the
  // processing scale); valid on those pixels only. For benchmarks (sf_object_bench).
  FlowField objects_semi_dense;
};

struct FramePair {
  cv::Mat image1, image2;  // 8-bit grey or BGR, same size
  cv::Mat instances1;      // CV_16U (or CV_8U) ids of frame 1, 0 = background; may be empty
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  bool intrinsics_known = false;  // false: K is assumed from the image size
  // Optional known camera motion frame 1 -> frame 2 (X2 = R X1 + t, e.g. from tf / odometry; the
  // scale of t does not matter). Its F = K^-T [t]x R K^-1 joins the background's RANSAC as one
  // more hypothesis and stands in when the SIFT estimate fails (background_flow.h, EgoPriorUse).
  // Used only with intrinsics_known (an F from assumed intrinsics would be a wrong constraint)
  // and a translation (none: no F).
  std::optional<RigidMotion> ego_prior;
};

// The objects' SGM directions that `options` give (PipelineOptions::object_sgm_paths).
int objectSgmPaths(const PipelineOptions& options);

class FlowPipeline {
 public:
  // Loads the model (kNetwork); throws semantic_flow::Error on a missing/corrupt model or bad
  // options.
  explicit FlowPipeline(PipelineOptions options);
  ~FlowPipeline();

  // One pair. Throws semantic_flow::Error on bad input (sizes, types).
  PipelineResult process(const FramePair& pair);

  // Streaming use (the nodelet): each frame's features are computed once and kept for the next
  // pair. Returns the flow from the previous frame to this one, or nothing for the first frame
  // (and after reset()). `instances` are this frame's masks (used for the next pair).
  // ego_prior: the camera motion from the previous frame to this one (see FramePair).
  std::optional<PipelineResult> push(const cv::Mat& image, const cv::Mat& instances,
                                     const Eigen::Matrix3d& K, bool intrinsics_known,
                                     const std::optional<RigidMotion>& ego_prior = std::nullopt);
  void reset();

  const PipelineOptions& options() const { return options_; }
  void setOptions(const PipelineOptions& options);  // keeps the loaded model when unchanged

 private:
  struct Frame;
  // The frame at the processing scale, without its features (cheap).
  std::shared_ptr<Frame> makeFrame(const cv::Mat& image, const cv::Mat& instances,
                                   const Eigen::Matrix3d& K, bool intrinsics_known) const;
  // Computes the frames' features, SIFT keypoints and (with `shrunk`) the features of their
  // shrunk copies, the independent jobs spread over two threads; returns the wall seconds.
  double computeFrames(const std::vector<Frame*>& frames, bool shrunk) const;
  FeatureMap computeFeatures(const cv::Mat& bgr) const;  // the configured descriptor
  // computeFeatures of the image shrunk by `factor` (> 1; PipelineOptions::object_scales).
  FeatureMap shrunkFeatures(const cv::Mat& bgr, double factor) const;
  PipelineResult run(const Frame& a, const Frame& b, double feature_seconds,
                     const std::optional<RigidMotion>& ego_prior) const;

  PipelineOptions options_;
  std::unique_ptr<FeatureExtractor> extractor_;
  std::shared_ptr<const Frame> previous_;
};

}  // namespace semantic_flow
