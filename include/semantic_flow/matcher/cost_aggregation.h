#pragma once
// Cost aggregation on sparse top-K matches (paper section 3.3): T iterations of
//   c_i^t(s) = 1/N sum_{j in N(i)} c_j^{t-1}(s)
// over a square window, evaluated on the union of the neighbours' label sets and truncated to
// the top-K after every iteration. Labels that the neighbours do not share lose score, which
// turns the aggregated best score into a confidence (confidence.h).
//
// A label s absent from neighbour j's list has no stored value; c_j(s) is taken as that
// neighbour's fill value f_j:
//  - kRawScore: f_j = the lowest stored score of j (its K-th). A label outside j's top-K scores
//    at most that, so this is the tightest bound the sparse list gives; a lower guess (e.g. the
//    global minimum) would let a single neighbour's missing list dominate the average.
//  - kSoftmax: scores are first turned into probabilities p ~ exp(score / T) over each pixel's K
//    candidates (the network was trained with a softmax) and f_j = 0: the probability mass
//    outside the top-K is what the top-K truncation already discards. Aggregated values are
//    then average probabilities in [0, 1], comparable across images and feature types.
// With v_j(s) = c_j(s) - f_j >= 0 the sum splits into sum_j f_j + sum_j v_j(s) over the labels
// j holds, both box sums, so the window is applied separably (rows, then columns) on sparse
// lists without changing the result.
#include "semantic_flow/matcher/topk_matches.h"

namespace semantic_flow {

enum class AggregationMode { kRawScore, kSoftmax };

struct AggregationOptions {
  int iterations = 4;
  int window = 5;  // odd side length of the square window
  AggregationMode mode = AggregationMode::kSoftmax;
  // kSoftmax only: p ~ exp(score / temperature). 1 for the network's dot products (its training
  // softmax); descriptors with scores in [-1, 1] (census) need a smaller one.
  float temperature = 1.f;
  // Each neighbour contributes its best `union_top` labels only (0 = all K: the paper's exact
  // union). Its lower-ranked labels are then treated like labels it does not hold, which in
  // kSoftmax mode drops probabilities below its union_top-th one (a small share of the mass
  // once a list is peaked). Cost is linear in union_top; sf_match_bench measures the
  // difference to the exact union.
  int union_top = 10;
  // Neighbours are spaced `stride` pixels apart (the window spans (window - 1) * stride + 1
  // pixels), so that matches queried on a stride grid (TopKSearchOptions::query_stride)
  // aggregate with their grid neighbours. 1 = the paper's dense window.
  int stride = 1;
};

// Per-pixel softmax over the stored candidates: scores become probabilities summing to 1 (same
// labels and order). Throws Error if temperature <= 0.
TopKMatches softmaxNormalise(const TopKMatches& matches, float temperature);

// Runs the aggregation (see the file comment). Neighbours outside the image or without
// candidates are left out of the average (N counts the others); a pixel without candidates
// (not queried) stays without. A union label that would land
// outside the second image for pixel i is not a candidate of i. The result keeps the input's K
// and window; in kSoftmax mode its scores are aggregated probabilities.
TopKMatches aggregateCosts(const TopKMatches& matches,
                           const AggregationOptions& options = AggregationOptions());

}  // namespace semantic_flow
