#pragma once
// Semi-dense -> dense flow: edge-aware interpolation (EpicFlow, Revaud et al. 2015: geodesic
// nearest matches + locally weighted affine models) followed by one step of variational
// refinement, as the paper does after its left-right check.
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"
#include "semantic_flow/interpolation/epic_interpolation.h"

namespace semantic_flow {

struct InterpolationOptions {
  enum class Method {
    // Our EpicFlow implementation (epic_interpolation.h). OpenCV 4.6's EdgeAwareInterpolator
    // is not offered: on Debian 12 it returns all-zero flow (see epic_interpolation.h).
    kEpic,
    kRic,  // cv::ximgproc::RICInterpolator (Hu et al. 2017), for comparison
  };
  Method method = Method::kEpic;
  EpicOptions epic;
  int ric_k = 128;  // RIC's default neighbourhood
  bool ric_fgs_post_processing = true;
  // Matches beyond this are thinned on a regular grid: EpicFlow works from ~5-10k DeepMatching
  // matches, and both interpolators' cost grows with the count (OpenCV's interpolators index
  // matches with int16).
  int max_matches = 30000;
  // One step of variational refinement (EpicFlow's energy: data + gradient constancy +
  // smoothness), OpenCV's VariationalRefinement with these iteration counts.
  bool variational_refinement = true;
  int fixed_point_iterations = 5;
  int sor_iterations = 5;
};

// `sparse.valid` marks the matches (CV_8U, != 0). Images are 8-bit grey or BGR of the flow's
// size. Throws semantic_flow::Error on size mismatches or fewer than `kMinMatches` matches.
FlowField densifyFlow(const cv::Mat& image1, const cv::Mat& image2, const FlowField& sparse,
                      const InterpolationOptions& options = InterpolationOptions());

constexpr int kMinInterpolationMatches = 3;

// One step of variational refinement of a dense CV_32FC2 flow in place (OpenCV's
// VariationalRefinement, EpicFlow's energy), with the options' iteration counts.
void refineFlowVariational(const cv::Mat& image1, const cv::Mat& image2, cv::Mat& flow,
                           const InterpolationOptions& options = InterpolationOptions());

}  // namespace semantic_flow
