#pragma once
// Choosing between candidate flows of one image region by how well image 2 confirms them:
// the census transform (Zabih and Woodfill 1994) of image 1 at p against image 2 at p + u(p).
// Census compares only the order of intensities, so it is indifferent to the exposure changes
// between frames that a plain intensity difference would mistake for bad flow. Not in the
// paper: FlowPipeline uses it to pick, per object, among the flows of several scale-adaptive
// cost rules (EpipolarCostOptions::alternative_level_exponent).
#include <vector>

#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"

namespace semantic_flow {

// The 5x5 census of a CV_8UC1 image: bit k of each CV_32S value says whether the k-th
// neighbour (row-major, the centre skipped: 24 bits) is darker than the centre. Borders are
// replicated. Throws Error on an empty or non-CV_8UC1 image. The same transform as
// matcher/census_descriptor.h, which spreads it into float vectors for the matcher's dot
// products; here one 32-bit word per pixel and a popcount keep the comparison of whole
// objects cheap.
cv::Mat censusBits(const cv::Mat& grey);

// The mean Hamming distance (0..24) between census1 at p and census2 at round(p + u(p)) over
// the pixels of `mask` (CV_8U, nonzero = in) where `flow` is valid and lands inside image 2;
// `count` (optional) receives their number. NaN when there is none. Throws Error on
// inconsistent sizes or types.
double meanCensusCost(const cv::Mat& census1, const cv::Mat& census2, const cv::Mat& mask,
                      const FlowField& flow, int* count = nullptr);

// The index of the candidate with the lowest meanCensusCost over `mask` (the first on a tie),
// -1 when no candidate has a pixel to compare (an empty FlowField has none). `costs` (optional)
// receives every candidate's (NaN for those without pixels).
int selectByCensus(const cv::Mat& census1, const cv::Mat& census2, const cv::Mat& mask,
                   const std::vector<const FlowField*>& candidates,
                   std::vector<double>* costs = nullptr);

}  // namespace semantic_flow
