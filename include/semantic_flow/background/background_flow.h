#pragma once
// Flow of the static background (paper section 4.3, after Yamaguchi et al. CVPR 2013):
//  1. F from SIFT matches outside every instance mask (RANSAC + 8-point, fundamental_estimation.h);
//     with known intrinsics also E (5-point) for comparison (and optionally for the flow).
//  2. The vz-ratio parameterisation: de-rotation u_w fitted to F, epipole o', and per pixel
//     d = delta * omega / (1 - omega) along the line through o' (epipolar_lines.h).
//  3. SGM over omega labels with the network's costs (4 paths as the paper), forward and
//     backward, left-right check -> semi-dense omega (sgm/bidirectional_sgm.h).
//  4. 3D-geometry extrapolation: a missing omega is predicted from the model omega = a delta
//     (the paper: "the vz-ratio is also proportional to delta_p") fitted to up to 50 omegas on
//     the segment from p to o' (background pixels only); ExtrapolationModel::kAffine fits a line
//     a delta + b instead.
//  5. Slanted planes (MotionSLIC-like, background/slanted_planes.h) -> dense smooth omega.
//
// Omega labels. The range comes from the SIFT inliers' vz-ratios (those at least
// range_min_delta_px from the epipole): their g = omega / (1 - omega)
// = d / delta, between the `range_low_percentile` and `range_high_percentile` percentiles,
// always including g = 0 (points at infinity), the upper end multiplied by
// `range_high_factor`, the side opposite the median's sign dropped (one_sided_range: v_z / Z
// has one sign over a static scene) and both ends widened by `range_margin_px` at the reference
// delta (SIFT rarely matches the fast road next to the car, whose flow is the largest). Labels are
// uniform in g -- the disparity d = delta * g is then uniform in pixels for every pixel -- with a
// step of 1 px at the reference delta (the `reference_delta_percentile` of the background pixels'
// delta), i.e. step_g = 1 / delta_ref; beyond `max_labels` the step grows to fit the range.
// With LabelFrame::kPlanesThroughEpipole (the default when instance masks are given) the labels
// are g / n(p) instead, so that a run of one label is a plane through the epipole (the road, the
// facades) rather than a constant depth; the range and the spacing then use g / n and delta * n.
// The backward search (image 2 -> image 1, F^T) uses the same policy on its own geometry.
//
// Degenerate motion. When F is not determined because a homography explains the background
// matches (pure rotation or no translation), the status is kDegenerate and the flow is the
// homography's (H p - p on every background pixel) -- correct for a pure rotation, whatever
// the depth; the omega maps stay NaN. An epipole at infinity (sideways motion) has no vz-ratio:
// kFailed with that reason (the per-object stage's disparity search covers that case).
#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>
#include <opencv2/features2d.hpp>

#include "semantic_flow/background/sift_matching.h"
#include "semantic_flow/background/slanted_planes.h"
#include "semantic_flow/flow_field.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/geometry/fundamental_estimation.h"
#include "semantic_flow/matcher/feature_map.h"
#include "semantic_flow/sgm/epipolar_cost_volume.h"
#include "semantic_flow/sgm/sgm_kernel.h"

namespace semantic_flow {

// How step 4 predicts a missing omega from the omegas on its segment towards o'.
//  kProportional: omega = a * delta with a the median of omega / delta. omega = v_z / Z, and a
//    plane's 1 / Z is affine in the image, so along a line through o' it is affine in delta; it
//    is proportional when the plane's vanishing line passes through o', as it does for the road
//    and for the facades along the street under forward motion (the paper's statement). The
//    median of one parameter ignores patches of wrong SGM values that tilt a line, whose error
//    a wide gap then amplifies: on the validation scenes (sf_run --scale 0.5) Fl-bg occ 17.08 %
//    against the line's 18.35 %, most of it on the pixels the extrapolation fills (Fl there 52 %
//    against 59 %). It is wrong for surfaces that are not planes through o' (a car at an angle
//    when there are no instance masks: on the two KITTI pairs at full resolution the line is
//    better, README "Figures").
//  kAffine: least squares omega = a * delta + b with one 3-sigma rejection pass (exact for every
//    plane; as good under small independent noise, worse under patches of gross errors).
enum class ExtrapolationModel { kProportional, kAffine };
ExtrapolationModel parseExtrapolationModel(const std::string& name);  // "proportional" / "affine"
const char* toString(ExtrapolationModel m);

struct BackgroundFlowOptions {
  // ---- 1. matching and F
  FundamentalOptions fundamental;  // RANSAC 8-point (threshold, iterations, degeneracy tests)
  int sift_features = 8000;        // cv::SIFT nfeatures (0 = all)
  float sift_ratio = 0.8f;         // Lowe's ratio test
  int foreground_margin_px = 5;    // instance masks are dilated by this before SIFT
  // The RANSAC inlier threshold of the SIFT fits (fundamental.inlier_threshold_px, in processing
  // pixels) is raised to at least this many pixels of the image SIFT runs on, per 1242 px of its
  // width (KITTI's): it stands for keypoint noise, like the homography and refinement scales
  // below, which are converted to processing pixels the same way, and SIFT's localisation error
  // grows with the keypoint's scale, which for one scene grows with the resolution. At --scale
  // 0.5 with SIFT on 1242 px inputs the default 1 processing px is 2 SIFT px already, and on
  // 621 px inputs at scale 1 the floor is 1 px (no change either way). At 1242 px and scale 1,
  // 1 px held too few of the rendered scenes' keypoints and E or F went astray (validation seed
  // 2002, 24 pairs at scale 1: three pairs had the epipole 22-114 px off, Fl-bg 11-42 %; with
  // 2 px pair 1's came within 15 px, Fl-bg 41.6 -> 7.5 %). A floor of 2 px on the 621 px demo
  // frames instead moved two of its seven pairs' epipoles 27 and 87 px off (Fl-bg 3.97 -> 10.11,
  // 27.47 -> 38.47) and mended one (8.36 -> 3.78). Figures in the README. 0 = off.
  double sift_min_threshold_px = 2.0;
  // With intrinsics, estimate E too (always, for the comparison); use it for the flow instead
  // of F (F = K^-T E K^-1) only when this is set and E succeeded.
  // Which epipolar geometry drives the flow: the 8-point F of the SIFT inliers, the 5-point E
  // (intrinsics known), or whichever of the two better explains independent matches
  // (estimateBackgroundFlow's check_matches: the network's confident matches on the background,
  // in the pipeline), by their median symmetric epipolar distance. Neither was fitted to those
  // matches, so the 8-point F's extra freedom does not win by itself. Why: on a street whose
  // road is texture-less, SIFT matches lie on distant facades, the 8-point F is close to a
  // homography's and can put the epipole 100 px off while fitting its own inliers to 1 px; E
  // fails on other pairs; the dense matches also cover the road (measured in the README).
  enum class Geometry { kFundamental, kEssential, kBestOnMatches };
  Geometry geometry = Geometry::kBestOnMatches;
  // Without calibrated intrinsics, kBestOnMatches still estimates E, with the K it is given (the
  // assumed one), and lets the network matches choose between it and F: a K far off makes E fit
  // them worse and F wins. Validation without calib/ (sf_run --scale 0.5): Fl-all 23.95 % with
  // F alone, 20.23 with this (19.75 calibrated); with the focal length scaled by 0.7 / 1.4 in
  // calib/, kBestOnMatches 20.85 / 19.86 against F alone's 24.23.
  bool essential_with_assumed_intrinsics = true;
  int check_max_matches = 20000;  // check_matches used at most (an even subsample)
  // The median decides while one of the two medians is at most this (processing pixels);
  // beyond, the mean truncated squared distance does (compareOnMatches in
  // geometry/fundamental_estimation.h: more than half the matches are outliers to both, so
  // the medians no longer say which fits). At full resolution the network's matches are worse
  // than at half (the 19 px receptive field sees less of a texture-less wall): on the
  // validation seed 2002 at scale 1, pair 5's medians were 15.2 px under an F with its epipole
  // 5200 px off and 16.3 px under an E with it 6 px off, and the F drove the flow (Fl-bg 48 %;
  // with this 5.3 %). At scale 0.5 no validation pair changes (README "Figures"). 0 = the
  // median always.
  double check_truncation_px = 2.0;
  // ---- 2./3. omega labels and SGM
  EpipolarCostOptions cost;  // 8 units per score unit: see epipolar_cost_volume.h
  SgmParams sgm = [] {
    SgmParams p;
    p.paths = 4;  // the paper: 4 directions
    return p;
  }();
  double range_low_percentile = 0.01, range_high_percentile = 0.99;
  double range_high_factor = 1.5;
  // A static scene lies in front of the camera, so g has the sign of v_z at every pixel: the
  // side opposite the inliers' median g keeps only range_margin_px (their noise), instead of
  // a percentile that a few wrong SIFT inliers can stretch (false: both sides as measured).
  bool one_sided_range = true;
  double range_margin_px = 6.0;
  // Only inliers at least this far from the epipole set the range (g = d / delta is noise
  // near it).
  double range_min_delta_px = 60.0;
  double reference_delta_percentile = 0.75;
  int max_labels = 192;
  // What one SGM label means at each pixel (labelNormalisation in background_flow.cpp).
  //  - kOmega: the paper's vz-ratio bins, the same g = omega / (1 - omega) at every pixel, so a
  //    run of equal labels is a surface at constant depth.
  //  - kPlanesThroughEpipole: g = h * n(p), n from the pixel's offset (u, v) to the epipole, so
  //    a run of equal labels h is a plane that contains the translation direction: the road
  //    below the epipole, the facades beside it. SGM's P1 then no longer holds texture-less
  //    road and facades at one depth (not in the paper; it follows from its own observation
  //    that omega is proportional to delta, which the extrapolation uses).
  //  - kBoth: the two as two label families of one search (EpipolarSearch::second_scale), SGM
  //    choosing per pixel, a change of family costing P2; twice the labels.
  //  - kAuto: kPlanesThroughEpipole when the foreground has pixels (instance masks given: what
  //    is left is the static structure), kBoth otherwise: without masks the background holds
  //    the cars too, surfaces at nearly constant depth, beside the road and the facades.
  // Validation (sf_run --scale 0.5, Fl-bg occ; seed 2002 24 pairs / seed 3003 12 pairs):
  // kOmega 14.03 / 16.55; kPlanesThroughEpipole with wall_slope 0.1 / 0.15 / 0.2 / 0.25 / 0.4
  // (min offset 20 px) 12.24 / 12.16 / 12.03 / 12.23 / 14.00 and 14.57 / 14.39 / 14.77 /
  // 15.00 / -; with 0.15 and a min offset of 5 / 10 / 20 / 40 px 12.24 / 11.97 / 12.16 / 12.47
  // and 14.44 / 14.42 / 14.39 / 14.87. On ../shared/data/kitti without masks (the oncoming car
  // of toolkit_2015 is then background) planes were worse: Fl-all 12.56 -> 14.68 at half scale.
  // kBoth (fifteenth session): with masks Fl-bg 12.29 / 14.57 against planes' 11.93 / 14.44;
  // without masks (sf_run --masks none, Fl-all occ on the seed 2002 set) omega 19.58, planes
  // 20.12, both 18.64; then on ../shared/data/kitti (no masks) 12.56 -> 12.08 at half scale.
  enum class LabelFrame { kOmega, kPlanesThroughEpipole, kAuto, kBoth };
  LabelFrame label_frame = LabelFrame::kAuto;
  // kPlanesThroughEpipole: n(p) = max(v, wall_slope * |u|, min_offset) / its
  // reference_delta_percentile over the background, min_offset = min_offset_width * the image
  // width (9.7 px at 621: around the epipole the labels stay plain vz-ratios).
  double wall_slope = 0.15;
  double min_offset_width = 1.0 / 64;
  float lr_tolerance_px = 1.5f;
  int backward_dilation_px = 4;
  // Matched pixels of the background within this many pixels of the foreground are dropped
  // after the left-right check (the extrapolation and the planes fill them): the network's
  // 19x19 receptive field sees the object there, and SGM spreads the object's vz-ratios into
  // the background beside it (a foreground-fattening halo that passes the check). Chosen on the
  // validation scenes (sf_run --scale 0.5, Fl-bg occ; seed 2002 24 pairs / seed 3003 12 pairs):
  // 0: 15.20 / 17.51, 3: 14.77 / 17.02, 6: 14.76 / 16.87, 9: 15.09 / 16.93, 12: 15.31 / 17.13.
  int sgm_foreground_margin_px = 6;
  // The same within this many pixels of the image border, where the receptive field reaches
  // into the network's zero padding: 0 / 3 / 6 / 9 / 12 px gave 14.76 / 14.18 / 14.03 / 14.04
  // / 14.20 and 16.87 / 16.65 / 16.55 / 16.69 / 17.20 on the same two validation sets.
  int sgm_border_margin_px = 6;
  // The same halo at the background's own depth edges (a tree crown before a facade or the
  // sky): with instance masks, a matched pixel whose |omega| exceeds sgm_depth_edge_ratio times
  // that of some matched pixel within sgm_depth_edge_margin_px is dropped (it lies on the near
  // side of a depth edge, where the halo is) and refilled. Without masks the cars are part of the
  // background and their edges are where the refill is worst (KITTI at half scale 12.08 -> 12.89
  // % Fl-all), so it is off there. Chosen on the validation scenes (Fl-bg occ as above; base
  // 11.94 / 14.44): ratio 2 with 3 / 4 / 6 / 8 / 10 px 11.73 / 14.19, 11.76 / 13.98, 11.91 /
  // 13.74, 12.15 / 13.73, 12.41 / 13.61; at 6 px ratio 1.5 11.98 / 13.71, 2.5 11.91 / 13.89.
  // Those figures had the missing pixels' NaN reach the erosion (an OpenCV CMP_NE quirk, fixed
  // in nearSideOfDepthEdges); with them kept out (nineteenth session, base 11.80 / 13.68 at 6
  // px): 2 / 3 / 4 / 6 / 9 px gave 11.62 / 14.19, 11.61 / 13.99, 11.67 / 13.49, 11.87 / 13.71,
  // 12.37 / 13.79. 0 px disables it.
  int sgm_depth_edge_margin_px = 4;
  double sgm_depth_edge_ratio = 2.0;
  // ---- 4. extrapolation
  int extrapolation_samples = 50;            // the paper: up to 50
  int extrapolation_min_samples = 6;         // fewer: no prediction (the planes fill it)
  double extrapolation_min_spread_px = 4.0;  // kAffine: delta spread below this: constant model
  ExtrapolationModel extrapolation_model = ExtrapolationModel::kProportional;
  bool extrapolation_both_sides = true;          // ExtrapolationOptions::both_sides
  bool extrapolation_stop_at_foreground = true;  // ExtrapolationOptions::stop_at_foreground
  // ---- 5. slanted planes
  // FlowPipeline scales planes.lambda_smooth by the square of its processing scale (see there).
  SlantedPlaneOptions planes;
  // ---- 6. the ground as the farthest surface below the horizon (not in the paper)
  // A ray below the horizon meets the ground unless something stands in front of it, so no
  // static point it sees is farther than the ground along it: |omega| >= the ground's |omega|.
  // With the translation parallel to the ground (a car on a road) the ground's vz-ratio is
  // b * (y - e_y) below the epipole's row (groundSlope). With instance masks, dense background
  // pixels more than ground_horizon_margin (a fraction of the image height) below that row are
  // raised to ground_bound_factor times it (raiseToGround): the texture-less or self-similar
  // pavement near the car that SGM matched as far away and the left-right check kept (the
  // sidewalk of validation pair 000015 of seed 2002: truth 59-142 px, estimate -2 to -10 px).
  // The factor leaves room for a kerb (a sidewalk 15 cm above the road is ~10 % nearer for a
  // camera 1.65 m up). Without masks it is off: a car driving away is background there and
  // farther than the ground. Validation (sf_run --scale 0.5, Fl-bg occ, sf_scenes seed 2002 24
  // pairs / seed 3003 12 pairs; off 11.67 / 13.49): with groundSlope's plain mode, factor 0.75 /
  // 0.85 / 0.9 / 0.93 / 1.0 gave 11.64 / 13.37, 11.46 / 13.20, 11.45 / 13.16, 11.42 / 13.10,
  // 11.67 / 13.27; margin 10 px of 188 (0.05) against 4 / 20 px: 11.43 / 13.09, 11.37 / 13.22;
  // also dropping the matched pixels under the bound before the extrapolation: 11.27 / 13.43
  // (with 0.85); with its farthest-peak rule at 0.9: 11.42 / 13.16, at 0.95 / 1.0 11.37 / 13.06
  // and 11.41 / 12.99. With ground_plane_fit (below) at 0.95 / 1.0: 11.25 / 13.23 and
  // 10.93 / 13.21. The factor was < 1 for the error of the slope-only model under the camera's
  // roll; a sidewalk is nearer than the road, so the bound never lowers it. 0 disables it.
  double ground_bound_factor = 1.0;
  double ground_horizon_margin = 0.05;
  // The bound's model: fitGroundPlane's plane with the horizon tilted about the epipole (true),
  // or groundSlope's slope alone. Validation as above at factor 1.0: the slope 11.41 / 12.99, the
  // tilted plane 10.93 / 13.21. The sweep's variants tilted the plane about the centre column
  // instead of the epipole (10.93 / 13.22 there): band 2.5 / 6 % 11.10 / 13.10 and 10.94 /
  // 13.32, 8 rounds 10.94 / 13.25, the horizon's row also free 10.96 / 13.32, only that row free
  // (no tilt) 11.41 / 13.37. Against the truth of these scenes the fitted tilt correlates 0.59
  // with the camera's roll (rms error 0.0075 over rms roll 0.0075 rad): the gain is on the pairs
  // with the largest roll (pair 18 of seed 2002: 0.017 rad, fitted 0.020).
  bool ground_plane_fit = true;
  // ---- stop early (benchmarking the steps); later outputs stay empty
  bool run_extrapolation = true;
  bool run_slanted_planes = true;
};

// The ground's vz-ratio as a plane in the image: sign * omega = a x + b y + c. A plane's 1 / Z is
// linear in the pixel coordinates, and so is omega = v_z / Z. groundSlope's model is the case
// a = 0, c = -b * epipole_y (the translation parallel to the ground, no roll).
struct GroundPlane {
  double a = 0, b = 0, c = 0;
  double at(double x, double y) const { return a * x + b * y + c; }
  static GroundPlane fromSlope(double slope, double epipole_y) {
    return GroundPlane{0.0, slope, -slope * epipole_y};
  }
};

enum class BackgroundStatus {
  kOk,
  kDegenerate,  // no translation: the flow is the homography's (status_text says so)
  kFailed,      // no usable geometry (too few matches, bad fit, epipole at infinity)
};
const char* toString(BackgroundStatus s);

// "F" / "E" / "best" (BackgroundFlowOptions::Geometry); throws semantic_flow::Error otherwise.
BackgroundFlowOptions::Geometry parseBackgroundGeometry(const std::string& name);
// "omega" / "planes" / "auto" (BackgroundFlowOptions::LabelFrame); throws semantic_flow::Error
// otherwise.
BackgroundFlowOptions::LabelFrame parseLabelFrame(const std::string& name);
const char* toString(BackgroundFlowOptions::LabelFrame f);

// What became of an ego-motion prior (estimateBackgroundFlow's prior_F, e.g. from tf): none
// given; an extra RANSAC hypothesis that a SIFT sample out-ranked; the best-ranked hypothesis
// (refined on its inliers, then used); or the fallback F because the SIFT estimate failed
// (too few matches, degenerate, bad fit), used as it is.
enum class EgoPriorUse { kNone, kRankedLower, kSelected, kFallback };
const char* toString(EgoPriorUse u);

// Seconds of the background's steps: SIFT matching with F / E, the vz-ratio SGM with its
// left-right check, the extrapolation, the slanted planes.
struct BackgroundTimings {
  double matching = 0, sgm = 0, extrapolation = 0, slanted_planes = 0;
};

struct BackgroundFlowResult {
  BackgroundStatus status = BackgroundStatus::kFailed;
  std::string status_text;
  EpipolarFit fit;  // F from SIFT (8-point RANSAC)
  bool has_essential = false;
  EssentialFit essential;                            // E (5-point), when intrinsics were known
  Eigen::Matrix3d F_used = Eigen::Matrix3d::Zero();  // what the flow used
  bool used_essential = false;                       // F_used came from E
  // kBestOnMatches: median symmetric epipolar distance (px) of the check matches under F and
  // under E's F, and how many were used; NaN / 0 when no comparison was made. check_truncated:
  // both medians exceeded check_truncation_px and the truncated scores (rms, px) decided.
  double check_median_F_px = NAN, check_median_E_px = NAN;
  int check_matches = 0;
  bool check_truncated = false;
  double check_truncated_F_px = NAN, check_truncated_E_px = NAN;
  EgoPriorUse prior_use = EgoPriorUse::kNone;
  Eigen::Matrix3d homography = Eigen::Matrix3d::Identity();  // kDegenerate only
  Eigen::Vector2d epipole = Eigen::Vector2d::Zero();         // o', image 2 (pixels)
  bool epipole_at_infinity = false;
  Eigen::Vector3d rotation = Eigen::Vector3d::Zero();  // de-rotation w (rotation vector)
  // Omega labels (see the header comment).
  std::vector<float> omega_labels;     // omega of each forward label (at n(p) = 1)
  float omega_min = 0, omega_max = 0;  // the range the labels cover over the background
  // The label frame used (kAuto resolved).
  BackgroundFlowOptions::LabelFrame label_frame = BackgroundFlowOptions::LabelFrame::kOmega;
  double reference_delta = 0;
  // CV_32F image size, NaN where missing (and on foreground pixels).
  cv::Mat omega_sgm, omega_extrapolated, omega_dense;
  cv::Mat delta;  // CV_32F |p + u_w(p) - o'| for every pixel
  // Image size, valid on background pixels that have the step's omega.
  FlowField flow_sgm, flow_extrapolated, flow_dense;
  cv::Mat superpixels;  // CV_32S labels of the slanted-plane stage (-1 = foreground)
  SlantedPlaneStats plane_stats;
  BackgroundTimings seconds;
  int sift_matches = 0;  // ratio-test matches on the background
  int background_pixels = 0;
  int sgm_valid = 0;           // forward SGM labels
  int lr_kept = 0;             // after the left-right check
  int margin_dropped = 0;      // matched, then dropped by sgm_foreground / border_margin_px
  int depth_edge_dropped = 0;  // matched, then dropped by sgm_depth_edge_margin_px
  int extrapolated = 0;        // pixels filled by the extrapolation
  double ground_slope = 0;     // groundSlope's b (0: not estimated, see ground_bound_factor)
  GroundPlane ground;          // fitGroundPlane's plane from that slope (b = 0: none)
  int ground_raised = 0;       // dense pixels raised to the ground's bound
};

// Images in which to look for the SIFT matches when the flow is computed on a reduced copy (the
// pipeline at processing_scale < 1): keypoints are found at this resolution, where small or
// distant texture still has corners (at half resolution a synthetic drive kept 165 matches of
// 298 and its F lost the epipole by up to 200 px), and their coordinates are mapped to the flow's
// pixel grid (the centre-aligned mapping cv::resize uses). Both 8-bit grey or BGR, one size.
struct SiftSource {
  cv::Mat image1, image2;
};

// Precomputed SIFT of both images (on the images SIFT would run on: SiftSource's when given,
// else the flow's); they must have been found with BackgroundFlowOptions::sift_features.
struct SiftCache {
  const SiftKeypoints* image1 = nullptr;
  const SiftKeypoints* image2 = nullptr;
};

// image1/2: 8-bit grey or BGR, same size. features1/2: full-image FeatureMaps of that size.
// foreground: CV_8U (!= 0 = some instance), image-sized, or empty. K: intrinsics (the camera's
// when intrinsics_known, else e.g. assumedIntrinsics(size): only the de-rotation uses it then).
// Throws Error on size/type mismatches; geometry failures are reported in the status.
// prior_F (optional): the F of a known ego motion (x2^T F x1 = 0 at this resolution, e.g.
// fundamentalFromMotion(K, tf's motion)); see EgoPriorUse for how it is used.
// check_matches (optional, image-sized): independent matches (valid pixels; foreground ones are
// ignored) that choose between F and E with Geometry::kBestOnMatches; without them, or without
// an E, F is used.
// sift_cache (optional): the images' SIFT, found beforehand (detectSift).
// on_geometry (optional): called with F_used once the geometry is final and the stage will end
// kOk, before the SGM, so that a caller can start work that needs only the background's F (the
// pipeline's objects) beside the dense stages. Not called when the stage fails or degenerates.
BackgroundFlowResult estimateBackgroundFlow(
    const cv::Mat& image1, const cv::Mat& image2, const FeatureMap& features1,
    const FeatureMap& features2, const cv::Mat& foreground, const Eigen::Matrix3d& K,
    bool intrinsics_known, const BackgroundFlowOptions& options = {},
    const Eigen::Matrix3d* prior_F = nullptr, const SiftSource* sift_source = nullptr,
    const FlowField* check_matches = nullptr, const SiftCache* sift_cache = nullptr,
    const std::function<void(const Eigen::Matrix3d&)>& on_geometry = {});

// ---- the steps, exposed for tests, the benchmark and other stages

// Step 1 alone: SIFT matches on the background (keypoints of image 1 outside the dilated
// foreground), F by RANSAC 8-point (prior_F: an extra hypothesis, see estimateFundamental),
// and E (5-point) when intrinsics_known, or with the given (assumed) K for kBestOnMatches when
// essential_with_assumed_intrinsics.
struct BackgroundGeometry {
  std::vector<cv::Point2f> p1, p2;  // ratio-test SIFT matches
  EpipolarFit fit;
  bool has_essential = false;
  EssentialFit essential;
  double seconds = 0;
};
BackgroundGeometry estimateBackgroundGeometry(const cv::Mat& image1, const cv::Mat& image2,
                                              const cv::Mat& foreground, const Eigen::Matrix3d& K,
                                              bool intrinsics_known,
                                              const BackgroundFlowOptions& options = {},
                                              const Eigen::Matrix3d* prior_F = nullptr,
                                              const SiftSource* sift_source = nullptr,
                                              const SiftCache* sift_cache = nullptr);

// Flow of omega along the lines of `field`: p' = rotated(p) + disparityFromOmega(delta, omega)
// * direction(p). NaN omegas (or omega >= 1) give invalid pixels. Throws for an epipole at
// infinity.
FlowField flowFromOmega(const EpipolarLineField& field, const cv::Mat& omega);
// The inverse: omega of a flow field along the lines of `field` (its component along the line;
// NaN where invalid).
cv::Mat omegaFromFlow(const EpipolarLineField& field, const FlowField& flow);

// The matched pixels on the near side of a depth edge (BackgroundFlowOptions::
// sgm_depth_edge_margin_px): CV_8U, 255 where |omega| (CV_32F, NaN = missing) exceeds `ratio`
// times the smallest |omega| of the matched pixels within `radius_px` (a square window). Throws
// Error for another type, a negative radius or a ratio below 1.
cv::Mat nearSideOfDepthEdges(const cv::Mat& omega, int radius_px, double ratio);

// The slope b of the ground's vz-ratio omega = sign * b * (y - epipole_y) (b > 0; sign = +1 when
// larger omega is nearer) from the matched pixels of `omega` (CV_32F, NaN = missing) on
// `background` (CV_8U) at least `first_row_offset` (>= 1) rows below the epipole's row, from the
// histogram of their sign * omega / (y - epipole_y) in bins of 2 % (smoothed over three): the
// road is a surface below the horizon with a single slope, while facades, trees and wrong
// matches spread over many. Of its peaks, the one with the smallest slope and at least half the
// highest one's support (the farthest surface: a sidewalk beside the road is a second peak ~10 %
// steeper, sometimes the higher one), located at the mean of its three bins. Returns 0 with
// fewer than `min_samples` positive samples. Throws Error on bad input.
double groundSlope(const cv::Mat& omega, const cv::Mat& background, double epipole_y, double sign,
                   int first_row_offset, int min_samples = 300);

// Refines groundSlope's model to a plane with the ground's horizon tilted about the epipole,
// sign * omega = a (x - e_x) + b (y - e_y): `iterations` rounds of least squares over the matched
// pixels (as in groundSlope) whose sign * omega lies within `tolerance` (relative) of the current
// plane. Why: the camera's roll tilts the ground's omega across the image (its horizon is the
// line through the epipole parallel to the road), and on a wide road the slope alone then leaves
// one side's pavement beyond the bound's reach. The band (4 %) is narrower than the ~10 % step to
// a sidewalk, so the plane stays on the surface groundSlope picked. The horizon's offset from the
// epipole's row (a vertical component of the translation: the car's pitch and bounce) is not
// fitted: freeing it lowered validation (see BackgroundFlowOptions::ground_plane_fit). Returns
// the slope-only plane when a round has fewer than `min_samples` pixels or ends with b <= 0.
// Throws Error on bad input or a slope <= 0.
GroundPlane fitGroundPlane(const cv::Mat& omega, const cv::Mat& background,
                           const Eigen::Vector2d& epipole, double sign, int first_row_offset,
                           double slope, double tolerance = 0.04, int iterations = 4,
                           int min_samples = 300);

// Raises the finite pixels of `omega` on `background` at least `first_row_offset` rows below the
// epipole's row to factor * sign * ground.at(x, y) where sign * omega is below it and the plane is
// positive; returns how many it raised. Throws Error on bad input.
int raiseToGround(cv::Mat& omega, const cv::Mat& background, double epipole_y, double sign,
                  const GroundPlane& ground, double factor, int first_row_offset);

struct ExtrapolationOptions {
  int samples = 50;
  int min_samples = 6;
  ExtrapolationModel model = ExtrapolationModel::kProportional;
  double min_spread_px = 4.0;                    // kAffine only
  float omega_min = -1e30f, omega_max = 0.999f;  // predictions are clamped to this range
  // Samples from both sides of p on its line through the epipole, nearest first (false: the
  // segment towards the epipole only, as the paper).
  bool both_sides = true;
  // A foreground pixel ends the walk on its side (false: it is skipped, as the paper).
  bool stop_at_foreground = true;
};
// Fills the NaN pixels of `omega` (CV_32F) that are background (background != 0) from
// `options.model` fitted to the measured omegas on p's line through `epipole` (image 1
// coordinates): the segment towards it, and with both_sides the ray beyond p too; missing pixels
// skipped, foreground ones skipped or (stop_at_foreground) ending the walk. `delta`: CV_32F per
// pixel. Returns the filled map; *filled counts the predictions.
cv::Mat extrapolateOmega(const cv::Mat& omega, const cv::Mat& delta, const cv::Mat& background,
                         const Eigen::Vector2d& epipole, const ExtrapolationOptions& options,
                         int* filled = nullptr);

}  // namespace semantic_flow
