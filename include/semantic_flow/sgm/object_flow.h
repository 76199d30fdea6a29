#pragma once
// Flow of one rigidly moving object (paper section 4.2): its fundamental matrix from the
// network's confident matches inside its mask, the 1D search along its epipolar lines with SGM
// over disparities, and the left-right consistency check -> semi-dense flow on the object.
// When F cannot be estimated (too few confident matches, degenerate or bad fit) the object
// falls back to the network's own confident matches, as the paper does.
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"
#include "semantic_flow/geometry/fundamental_estimation.h"
#include "semantic_flow/matcher/feature_map.h"
#include "semantic_flow/sgm/epipolar_cost_volume.h"
#include "semantic_flow/sgm/sgm_kernel.h"

namespace semantic_flow {

enum class ObjectFlowStatus {
  kOk,        // F estimated, SGM along its lines
  kFallback,  // F failed: the network's confident matches are the object's semi-dense flow
  kEmpty,     // no pixel in the mask
};
const char* toString(ObjectFlowStatus s);

// What one label of an object's SGM means (ObjectFlowOptions::label_frame).
enum class ObjectLabelFrame { kDelta, kWalls, kBoth };
const char* toString(ObjectLabelFrame f);
ObjectLabelFrame parseObjectLabelFrame(const std::string& s);  // delta|walls|both, throws Error

struct ObjectFlowOptions {
  FundamentalOptions fundamental;  // RANSAC 8-point (inlier threshold, iterations, ...)
  EpipolarCostOptions cost;        // aggregation 5x5 x 4, cost units
  SgmParams sgm;                   // P1 = 32, P2 = 256, paths
  // Disparity range: the disparity_percentile..(1 - disparity_percentile) quantiles of the
  // inlier matches' disparities, widened by disparity_margin_px on each side; at most
  // max_labels labels (coarser steps beyond). With delta-scaled labels (below) the margin is in
  // pixels at the object's median delta_p. sf_object_bench, 8 validation scenes, dense Fl-fg:
  // with plain disparities 12 px 33.5 %, 24 px 32.4 %, 32 px 32.2 % (the confident matches of a
  // big close object miss its largest disparities); with the scaled labels and 8 cost units per
  // score unit 6 px 26.21 %, 12 px 25.36 %, 24 px 25.34 % at 30 % more time per object.
  float disparity_margin_px = 12.f;
  // Labels scaled by the distance to the epipole (the background's parameterisation): label
  // value g moves pixel p by g * delta_p along its line, g = omega / (1 - omega) for the
  // object's own vz-ratio omega, so a surface at constant depth has one label however far its
  // pixels are from the epipole, where plain disparities change along it and cost SGM its P1 /
  // P2 at every step. Unlike a vz-ratio, g needs no motion in depth: with the epipole at
  // infinity (a car crossing in front of a static camera) the labels are plain disparities.
  bool scaled_labels = true;
  // kWalls: with scaled_labels and a finite epipole, g = h * max(|u|, min_offset) instead, (u, v)
  // the de-rotated pixel's offset from the epipole, min_offset = wall_min_offset_width * the image
  // width: a run of one label h is then a vertical plane that contains the object's translation --
  // the long side of a car parked along the street or driving along its heading, whose disparity
  // and g change all along it (the background's kPlanesThroughEpipole for its facades; not in the
  // paper). A face at constant depth (a car's back) spans several labels instead, so an object on
  // both sides of the vertical through its epipole (a car ahead in the lane: the back is what is
  // seen) keeps the delta-scaled labels. Validation (sf_run --scale 0.5, Fl-fg occ; seed 2002 24
  // pairs / seed 3003 12 pairs): delta-scaled 25.99 / 32.29; walls everywhere 25.53 / 30.97 (min
  // offset W / 64), 25.40 / 30.87 (W / 16), 25.38 / 31.26 (W / 8); with max(|u|, |v|) for the roofs
  // too 25.65 / 30.98; not on straddling objects 25.41 / 30.89 (W / 64). But on the test scenes
  // (seed 4242 6 and 12 pairs, the 1242x375 drive) 26.86 / 27.45 / 32.31 -> 31.04 / 30.27 / 31.63:
  // where a big textureless back faces the camera off to one side (a truck parked ahead on the
  // right) it now spans many labels, and SGM holds it at the side's values.
  // kBoth (the default): both label sets as two families of one search (EpipolarSearch::
  // second_scale), so SGM chooses per pixel, a change of family costing P2 (objects across
  // their epipole: the delta-scaled family only); twice the labels. Fl-fg 23.06 / 30.89 on the
  // validation sets, and on the test sets 26.32 / 26.06 / 31.94 (Fl-bg unchanged).
  ObjectLabelFrame label_frame = ObjectLabelFrame::kBoth;
  double wall_min_offset_width = 1.0 / 64;
  // The quantile: the objects whose holes the planes fill worst are near ones whose largest
  // disparities the confident matches barely reach (most of those pixels under-estimated), so
  // the range keeps nearly all the inliers. sf_run --scale 0.5, Fl-fg occ, seed 2002 24 pairs /
  // seed 3003 12 pairs: 0: 18.92 / 22.99, 0.01: 18.43 / 23.27, 0.02: 18.24 / 23.15, 0.05:
  // 18.69 / 23.32, 0.1: 18.34 / 25.13.
  double disparity_percentile = 0.02;
  int max_labels = 192;
  // Left-right check: round-trip tolerance in pixels. Stricter than the background's 1.5: the
  // slanted planes fill what it rejects from the object's surviving pixels, and a near miss
  // that passes pulls its plane. Chosen on the validation scenes (sf_run --scale 0.5, Fl-fg occ,
  // seed 2002 24 pairs / seed 3003 12 pairs): 3: 20.21 / 25.67, 1.5: 19.85 / 24.59, 1.0: 19.72
  // / 24.09, 0.8: 19.70 / 24.12, 0.5: 19.89 / 24.48, 0.25: 22.09 / 26.55.
  float lr_tolerance_px = 1.0f;
  // Backward search region: the forward matches splatted into image 2, dilated by this.
  int backward_dilation_px = 4;
  // The background's F (when the caller passes one) as one more hypothesis: parked cars move
  // exactly with the background, and so do the epipolar lines of cars driving parallel to the
  // camera. It is scored on the object's own matches like the RANSAC winner (inliers within its
  // threshold; when both pass their checks, the lower median squared epipolar distance wins).
  // Its parameters come from the background, so a fit that the object's matches alone cannot
  // determine (too few of them, collinear, explained by a homography) can still be checked
  // against it: min_background_matches matches suffice.
  bool background_hypothesis = true;
  int min_background_matches = 8;
  // A fixed hypothesis needs fewer inliers than one fitted to the matches to be significant: a
  // uniformly wrong match lands within 1 px of a given line by chance 1-2 % of the time in the
  // matcher's 400x200 window, while a free F (7 parameters) absorbs far more. So the background's F
  // is accepted with this share of inliers (the free fit needs FundamentalOptions::
  // min_inlier_ratio); measured with sf_object_bench: objects whose own fit failed on bad
  // matches are better served by SGM along the background's lines than by those matches.
  double background_min_inlier_ratio = 0.25;
  // When the object's own fit failed and the background's F failed only that inlier share (it
  // has min_background_matches inliers), the object still takes the background's F rather than
  // falling back to the network's matches (the paper's fallback; false restores it). The
  // network's matches fail on an object when its flow is beyond their reach: a near car
  // expanding between the frames, a reflective body, much of it leaving the image. Most such
  // objects in a street are parked, and SGM along the background's lines, with the
  // scale-adaptive costs, finds their flow where the matcher's 2D search did not; for a moving
  // one the lines are wrong, but so are the matches it would fall back to. Measured on the
  // validation scenes (sf_run --scale 0.5, Fl-fg occ, seed 2002 24 pairs / seed 3003 12 pairs):
  // fallback 20.79 / 28.82, last resort 19.85 / 24.59 (5 of the 6 objects over 2000 px it
  // takes are parked; the fallback's pixels had Fl 80-93 %). The test scenes hold one such
  // object (seed 4242, 12 pairs: 26.82 -> 26.81; the drive 30.49 -> 30.50).
  bool background_last_resort = true;
  // The object's own F is fitted to the very matches the two hypotheses are compared on, so its
  // 7 free parameters lower its median even for a parked car, whose true F is the background's.
  // With held_out_selection, when the own fit wins that comparison, it is fitted again on every
  // other match and both are scored on the remaining half (MSAC: squared epipolar distance
  // truncated at the RANSAC threshold): the background's F is taken when it explains the
  // held-out matches at least as well (cross-validated model selection).
  bool held_out_selection = true;
  // ... or worse by at most held_out_margin of the held-out matches, each counted at the MSAC
  // truncation (thr^2): the background's F has no free parameter left, while the half fit that
  // the comparison needs still absorbs the consistent wrong matches of a reflective or
  // texture-less face. 0 = "at least as well". Additive rather than a factor on the score, so
  // that gross outliers (which cost both hypotheses the same thr^2) cannot shrink the gap: a car
  // crossing the road loses nearly all its matches under the background's F. Chosen on the
  // validation scenes (sf_run --scale 0.5, Fl-fg occ, seed 2002 24 pairs / seed 3003 12 pairs):
  // 0: 23.07 / 30.89, 0.1: 21.53 / 29.28, 0.18: 20.92 / 29.30, 0.25: 20.78 / 28.82,
  // 0.4: 20.89 / 28.76 (a factor of 2 on the score instead: 20.82 / 28.82).
  double held_out_margin = 0.25;
  // With calibrated intrinsics (ObjectFlowInputs::intrinsics_known), an object whose 8-point
  // fit failed tries the 5-point essential matrix (estimateEssential) before falling back.
  bool essential_hypothesis = true;
  // ... and with the assumed intrinsics too when K is not calibrated: the rescued E is still
  // ranked against the background's F and must pass the same inlier checks. Validation without
  // calib/ (sf_run --scale 0.5): Fl-fg 25.28 % without, 24.77 with (24.86 calibrated).
  bool essential_with_assumed_intrinsics = true;
};

struct ObjectFlowResult {
  int instance_id = 0;
  ObjectFlowStatus status = ObjectFlowStatus::kEmpty;
  std::string status_text;
  EpipolarFit fit;                      // F and its RANSAC statistics (also on fallback)
  bool background_F = false;            // fit.F is the background's F (see ObjectFlowOptions)
  bool held_out_background = false;     // ... chosen by the held-out comparison
  bool last_resort_background = false;  // ... as background_last_resort (its fit.status is not Ok)
  bool essential_F = false;             // fit.F is the 5-point E's (the 8-point fit had failed)
  Eigen::Vector2d epipole = Eigen::Vector2d::Zero();  // image 2, pixels (if finite)
  bool epipole_at_infinity = false;
  int pixels = 0;             // mask pixels
  int confident_matches = 0;  // confident network matches inside the mask
  int sgm_valid = 0;          // pixels with an SGM label
  int lr_kept = 0;            // pixels surviving the left-right check
  float disparity_min = 0, disparity_max = 0;
  FlowField flow;  // image size; valid on the object's surviving pixels
  // The forward search and its labels that survived the left-right check (roi-sized CV_32F, < 0
  // = none), kept when the labels are delta-scaled (search.scale non-empty) for the slanted
  // planes (background/slanted_planes.h: slantedPlaneFlow); depth_sign: +1 when the inliers'
  // median label expands (the object approaches), -1 otherwise.
  EpipolarSearch search;
  cv::Mat kept_labels;
  // Roi-sized CV_32F distance to the epipole when search.scale is not that (kWalls); empty
  // otherwise (kBoth: search.scale is delta, its second family scales by second_scale).
  cv::Mat delta;
  double depth_sign = 1.0;
  double seconds = 0;
};

// Per-frame inputs beyond the features, all optional.
struct ObjectFlowInputs {
  // The background's F (x2^T F x1 = 0, same scale as the features), or zero when there is none
  // (see ObjectFlowOptions::background_hypothesis).
  Eigen::Matrix3d background_F = Eigen::Matrix3d::Zero();
  // K is the camera's calibration, not a guess (see ObjectFlowOptions::essential_hypothesis).
  bool intrinsics_known = false;
  // Features of shrunk copies of frame 1 / frame 2 for scale-adaptive costs
  // (buildEpipolarCostVolume), or empty.
  std::vector<ScaledFeatures> levels1, levels2;
};

// `mask`: CV_8U image-sized, the object's pixels in image 1. `confident`: the matcher's
// confident matches (FlowField, valid where confident) for the whole image. `features1/2`:
// full-image features of both frames. `K`: intrinsics (assumedIntrinsics(size) when unknown).
ObjectFlowResult estimateObjectFlow(const FeatureMap& features1, const FeatureMap& features2,
                                    const cv::Mat& mask, const FlowField& confident,
                                    const Eigen::Matrix3d& K, int instance_id,
                                    const ObjectFlowOptions& options = ObjectFlowOptions(),
                                    const ObjectFlowInputs& inputs = ObjectFlowInputs());

// estimateObjectFlow under several scale rules at once (FlowPipeline's object_scale_rules):
// result r is the object's flow with options.cost.alternative_level_exponent = rules[r]. The
// rules change only the costs, so the F fit, the searches and each label's score on each pair
// of copies are computed once for all of them (sgmWithLeftRightCheckRules: the backward search's
// geometry comes from the union of the rules' forward footprints); SGM, the left-right check
// and the flow are per rule. A result that no cost changes (an empty mask, a fallback to the
// network's matches) is the same for every rule. Every result's `seconds` is the object's whole
// time, all rules together. Throws Error as estimateObjectFlow does, and on an empty rule list.
std::vector<ObjectFlowResult> estimateObjectFlows(const FeatureMap& features1,
                                                  const FeatureMap& features2, const cv::Mat& mask,
                                                  const FlowField& confident,
                                                  const Eigen::Matrix3d& K, int instance_id,
                                                  const ObjectFlowOptions& options,
                                                  const ObjectFlowInputs& inputs,
                                                  const std::vector<float>& rules);

// The disparity labels for a range [lo, hi] (pixels): 1 px steps, or max_labels evenly spaced.
std::vector<float> disparitySteps(float lo, float hi, int max_labels);

// ObjectFlowOptions::held_out_selection's test: the own F fitted (estimateFundamental with
// `fo`) on the even-indexed matches, it and background_F scored on the odd-indexed ones by MSAC;
// true when the background's score exceeds the own F's by at most `margin` times the number of
// held-out matches times thr^2 (ObjectFlowOptions::held_out_margin), or when the half fit fails
// its checks (the own F was marginal). Exposed for tests.
bool heldOutPrefersBackground(const Eigen::Matrix3d& background_F,
                              const std::vector<cv::Point2f>& p1,
                              const std::vector<cv::Point2f>& p2, const FundamentalOptions& fo,
                              double margin = 0.0);

}  // namespace semantic_flow
