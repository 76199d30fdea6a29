#pragma once
// Slanted-plane smoothing of the background's vz-ratios, after Yamaguchi et al.'s StereoSLIC /
// MotionSLIC (ECCV 2012 / CVPR 2013; the paper's section 4.3): the image is cut into
// superpixels, each carries a plane omega = A (x - x_c) + B (y - y_c) + C, and every pair of
// neighbouring superpixels a boundary type (coplanar, hinge, occlusion with a named occluder).
// Block coordinate descent over
//   E = sum_p [ lambda_colour |Lab(p) - mu_s|^2 / colour_scale^2 + lambda_position |p - c_s|^2 /
//   S^2
//             + lambda_data w_p rho(r_p) ] + lambda_boundary * #(4-neighbours in other superpixels)
//     + lambda_smooth * sum_{i~j} E_ij(type),
// with r_p = delta_p (omega_s(p) - omega_p) the disparity residual in pixels (delta_p =
// |p + u_w(p) - o'|, so a residual is what it costs in flow), rho = Huber at data_huber_px, and
//   coplanar:  mean over S_i u S_j of delta^2 (omega_i - omega_j)^2   (the planes agree everywhere)
//   hinge:     lambda_hinge + mean over the shared boundary B_ij of the same (they meet there)
//   occlusion: lambda_occlusion, only allowed when the occluder is in front of the occluded
//              plane (larger |omega|, i.e. closer) on at least 90 % of B_ij; otherwise
//              lambda_occlusion + lambda_violation.
// Blocks: (a) planes, a few sweeps of weighted least squares over all planes at once, one sparse
// system as Yamaguchi et al. solve it (IRLS weights of the Huber data term; the coplanar / hinge
// terms couple neighbouring planes, so texture-less or saturated superpixels without any omega
// get their planes from their neighbours; SlantedPlaneOptions::joint_planes = false solves each
// superpixel's 3x3 system with its neighbours' planes fixed instead); (b) boundary types, each
// pair's cheapest type given the planes; (c) assignments, each boundary pixel moves to the
// neighbouring superpixel of lowest pixel energy (colour, position, data, boundary length); then
// means and centres are updated.
//
// Against Yamaguchi et al., stated: the pixel-assignment step ignores how a move changes the
// boundary-type terms (it uses the boundary length only, as their SPS-Stereo code, the paper's
// [Yamaguchi14], does) and does not keep superpixels connected. SPS-Stereo refuses a move that
// would cut a superpixel (a local test on the 8-neighbour ring); that test, with the region's
// pieces of one SLIC region numbered apart, lost 0.03-0.24 points of Fl-bg on all five
// evaluation sets (README, twenty-sixth session), so it is not used. The omegas are the fixed
// input of the energy (the SGM + extrapolated map, as SPS-Stereo takes its SGM disparities), so
// this stage smooths and fills the semi-dense estimate rather than re-matching. Superpixels
// start from OpenCV's SLIC (ximgproc) on the Lab image.
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"
#include "semantic_flow/sgm/epipolar_cost_volume.h"

namespace semantic_flow {

struct SlantedPlaneOptions {
  int superpixel_size = 20;  // SLIC region size S (pixels)
  float slic_ruler = 15.f;   // SLIC compactness
  int slic_iterations = 10;
  // Block-coordinate-descent rounds and the data term's Huber threshold (px of disparity),
  // chosen on the validation scenes (first 8 pairs of sf_scenes --seed 2002, sf_run --scale
  // 0.5, Fl-bg occ): 5 rounds / 2 px 21.16 %, 1 px 19.86, 0.5 px 19.88, 4 px 22.11; 1 px with
  // 7 / 10 / 15 rounds 19.58 / 19.25 / 19.17. A lower threshold makes the planes less pulled by
  // the SGM's and the extrapolation's outliers; more rounds let the assignment settle.
  int rounds = 10;
  int plane_sweeps = 3;  // sweeps of the plane block per round
  // The plane block: every plane at once, one sparse 3N x 3N system per sweep (IRLS weights from
  // the current planes), as Yamaguchi et al. solve it; false = one 3x3 solve per superpixel, its
  // neighbours' planes fixed (Gauss-Seidel, before the twenty-fifth session). Both minimise the
  // same energy. sf_run --scale 0.5, Fl-bg / Fl-fg occ, sweeps -> joint: validation seed 2002
  // 24 pairs 10.93 / 14.95 -> 10.97 / 15.21, seed 3003 12 pairs 13.21 / 19.80 -> 13.23 / 19.58;
  // test seed 4242 6 pairs 8.34 / 20.25 -> 8.23 / 19.66, 12 pairs 10.91 / 21.50 -> 10.84 / 21.31,
  // the 1242x375 drive 4.52 / 16.62 -> 4.51 / 16.72; KITTI (no masks) Fl-all 12.08 -> 12.51 at
  // half scale, 9.80 -> 9.68 at full resolution. The reference's method at no loss overall.
  bool joint_planes = true;
  double data_huber_px = 1.0;
  // Weight of pixels whose omega was extrapolated rather than matched (w_p; matched: 1). 0.5
  // until the extrapolation sampled both sides of each pixel (thirteenth session); since then
  // the extrapolated omegas are as good a guide (sf_run --scale 0.5, Fl-bg occ, 0.5 / 0.75 / 1:
  // validation seed 2002, 24 pairs, 15.52 / 15.29 / 15.29; seed 3003, 12 pairs, 18.61 / 18.40
  // / 18.26).
  double extrapolated_weight = 1.0;
  double lambda_data = 1.0;
  double lambda_colour = 1.0, colour_scale = 12.0;  // Lab units
  double lambda_position = 1.0;
  double lambda_boundary = 0.5;
  // Pair terms, in px^2 of disparity, multiplied by lambda_smooth (~ a superpixel's pixel count
  // times the data weight, so one pair weighs like one superpixel's data). FlowPipeline gives
  // the background's planes 150 s^2 at processing scale s; the objects' keep 150.
  double lambda_smooth = 150.0;
  double lambda_hinge = 1.0;
  double lambda_occlusion = 6.0;
  double lambda_violation = 20.0;
};

enum class BoundaryType { kCoplanar, kHinge, kOcclusion };

struct SlantedPlaneBoundary {
  int i = 0, j = 0;  // superpixels, i < j
  BoundaryType type = BoundaryType::kCoplanar;
  int occluder = -1;  // i or j for kOcclusion
  int length = 0;     // boundary pixels
};

struct SlantedPlaneStats {
  int superpixels = 0;
  int coplanar = 0, hinge = 0, occlusion = 0;
  int rounds = 0;
  int moved_pixels = 0;       // pixel reassignments over all rounds
  int empty_superpixels = 0;  // superpixels without any omega (planes from neighbours)
};

struct SlantedPlaneResult {
  cv::Mat omega;                        // CV_32F, the planes' omega on region pixels, NaN elsewhere
  cv::Mat labels;                       // CV_32S superpixel of each region pixel, -1 elsewhere
  std::vector<Eigen::Vector3d> planes;  // (A, B, C) per superpixel
  std::vector<Eigen::Vector2d> centres;  // (x_c, y_c) per superpixel
  std::vector<SlantedPlaneBoundary> boundaries;
  SlantedPlaneStats stats;
};

// image: 8-bit grey or BGR. omega: CV_32F, NaN = missing. measured: CV_8U, != 0 where omega was
// matched (weight 1), elsewhere extrapolated (extrapolated_weight); may be empty (all matched).
// delta: CV_32F. region: CV_8U, != 0 = background pixels to cover. depth_sign: +1 when larger
// omega is closer (forward motion, v_z > 0), -1 otherwise. initial_labels: CV_32S superpixels to
// start from instead of SLIC (>= 0; may be empty). Throws Error on size/type mismatches.
SlantedPlaneResult fitSlantedPlanes(const cv::Mat& image, const cv::Mat& omega,
                                    const cv::Mat& measured, const cv::Mat& delta,
                                    const cv::Mat& region, double depth_sign,
                                    const SlantedPlaneOptions& options = {},
                                    const cv::Mat& initial_labels = cv::Mat());

// The same stage on one rigid object's delta-scaled epipolar search (sgm/object_flow.h keeps it):
// the labels that survived the left-right check (`kept`: the search roi's size, CV_32F, < 0 =
// none) become vz-ratios omega = g / (1 + g) for label value g (a rigid object's omega, like the
// static scene's, is affine on each planar face), the planes cover the search's mask, and their
// omega maps back to flow: p -> origin + delta g direction. Returns image-sized flow (`size`),
// valid where the planes gave a finite omega < 1. image1: frame 1 (the features' size). Throws
// Error when the search has no per-pixel scale or sizes disagree. `delta` (roi-sized CV_32F):
// the pixels' distance to the epipole when the search's scale is not that distance itself (labels
// normalised further, ObjectFlowOptions::label_frame); empty = the scale. `row_envelope`: the
// planes' omega is raised to its row-wise envelope over the mask before it becomes flow
// (interpolation/row_envelope.h: a vehicle's windows mirror the far street).
FlowField slantedPlaneFlow(const cv::Mat& image1, const EpipolarSearch& search, const cv::Mat& kept,
                           double depth_sign, const SlantedPlaneOptions& options = {},
                           const cv::Mat& delta = cv::Mat(), bool row_envelope = false);

}  // namespace semantic_flow
