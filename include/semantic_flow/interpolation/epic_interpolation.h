#pragma once
// Our EpicFlow interpolator (Revaud et al., CVPR 2015), written because OpenCV 4.6's
// ximgproc::EdgeAwareInterpolator returns an all-zero field on Debian 12 (measured: 400 matches
// of a constant (1,-1) flow on a smooth 100x100 image give (0,0) everywhere, for every
// lambda/sigma), besides asserting at 32767 matches and crashing when k > matches.
//
// Steps, as in the paper:
//  1. an edge-aware cost map: per-pixel cost = euclidean_cost + edge strength, where the edge
//     strength is the normalised colour gradient magnitude (EpicFlow uses SED edges; the
//     structured-forest model is not packaged in Debian, so gradients stand in for it);
//  2. a geodesic distance transform from all matches (Dijkstra on the 8-connected grid): each
//     pixel gets its geodesically nearest match;
//  3. a graph of matches whose geodesic cells touch, weighted by the geodesic distance across;
//     Dijkstra on it gives each match its k nearest matches (EpicFlow's approximation);
//  4. per match a locally weighted affine model fitted to those k matches with weights
//     exp(-a * d_geodesic) (Nadaraya-Watson average when the fit is ill-conditioned);
//  5. every pixel takes the affine model of its nearest match.
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"

namespace semantic_flow {

struct EpicOptions {
  int k = 100;                   // EpicFlow: nn = 100 neighbours for the affine fit
  float kernel_a = 1.0f;         // weight = exp(-a * d), d in cost units (edge ~ 1 across a border)
  float euclidean_cost = 0.02f;  // per-pixel step cost so that distance grows in flat regions
  float edge_scale = 1.0f;       // multiplies the normalised gradient (0..~1)
  bool affine = true;            // false: Nadaraya-Watson (piecewise-constant) interpolation
};

// Matches: pixels of `sparse` with valid != 0. Returns a dense field. Throws on < 3 matches.
FlowField epicInterpolate(const cv::Mat& image_bgr, const FlowField& sparse,
                          const EpicOptions& options = EpicOptions());

}  // namespace semantic_flow
