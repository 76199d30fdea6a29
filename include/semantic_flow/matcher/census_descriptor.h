#pragma once
// Classical baseline for the learned matcher: the census transform as a FeatureMap, so that it
// runs through the same top-K search, aggregation and confidence selection and the benchmark
// shows what learning adds.
//
// Each of the n = w*h - 1 window pixels gives +1/sqrt(n) if it is darker than the centre and
// -1/sqrt(n) otherwise; the dot product of two such vectors is 1 - 2 H / n for the Hamming
// distance H of the census bit strings, i.e. the classical census cost as a score in [-1, 1]
// (higher = better). The vector is zero-padded to a multiple of 16 floats for the SIMD dot.
#include <opencv2/core.hpp>

#include "semantic_flow/matcher/feature_map.h"

namespace semantic_flow {

struct CensusOptions {
  int window_width = 9;   // odd
  int window_height = 7;  // odd
};

// `image`: CV_8UC1, CV_8UC3 (BGR) or CV_8UC4 (BGRA). Borders are replicated. Throws Error on
// an empty image, an unsupported type or an even / too small window.
FeatureMap censusDescriptor(const cv::Mat& image, const CensusOptions& options = CensusOptions());

}  // namespace semantic_flow
