#pragma once
// Confident-match selection after cost aggregation (paper section 3.3): a threshold on the
// aggregated best score, chosen so that on average a given fraction (the paper: 60 %) of the
// pixels is confident; and, for the paper's comparison, a threshold on the entropy of the
// softmax over each pixel's K raw candidates.
#include <vector>

#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"
#include "semantic_flow/matcher/topk_matches.h"

namespace semantic_flow {

struct ConfidentMatches {
  // Best label per pixel as flow (dx, dy); valid = 255 where confident. Pixels without any
  // candidate have NaN flow and are never confident.
  FlowField matches;
  // The per-pixel confidence the decision used, higher = more confident (the aggregated best
  // score, or minus the entropy); NaN where a pixel has no candidate.
  cv::Mat confidence;   // CV_32F
  float threshold = 0;  // confident <=> confidence >= threshold
};

// The value t such that a `fraction` of `values` (NaNs ignored) is >= t: the (1 - fraction)
// quantile. Pool the values of several images to get the paper's dataset-wide threshold.
// Throws Error if fraction is outside (0, 1] or there is no finite value.
float thresholdForFraction(std::vector<float> values, double fraction);

// Per-pixel confidence maps (CV_32F, NaN where no candidate).
cv::Mat bestScoreConfidence(const TopKMatches& aggregated);
// Minus the entropy of softmax(score / temperature) over the pixel's stored candidates.
cv::Mat negativeEntropyConfidence(const TopKMatches& matches, float temperature);

// Best label of `matches`, confident where `confidence` >= threshold.
ConfidentMatches selectConfident(const TopKMatches& matches, const cv::Mat& confidence,
                                 float threshold);
// Same with the threshold taken from this image so that `fraction` of its pixels is confident.
ConfidentMatches selectConfidentFraction(const TopKMatches& matches, const cv::Mat& confidence,
                                         double fraction = 0.6);

}  // namespace semantic_flow
