#pragma once
// Sparse top-K matching (paper section 3.3 "Inference"): for every pixel of the first image the
// K best displacements ("labels") inside a 2D search window, scored by the dot product of the
// two images' features (higher = better). The dense cost volume (400x200 labels per pixel at
// KITTI resolution, ~300 GB) is never formed: only K (label, score) pairs per pixel are kept.
//
// Exhaustive search costs ~4.8e15 MAC per KITTI frame, so fastTopK() searches coarse-to-fine
// (exhaustive only on a downsampled pyramid level, then refining the parents' candidates) with
// PatchMatch-style propagation of the neighbours' candidates. exhaustiveTopK() is the reference
// it is measured against (measureRecall()) on crops.
#include <cstdint>
#include <vector>

#include <opencv2/core.hpp>

#include "semantic_flow/matcher/feature_map.h"

namespace semantic_flow {

// The displacement range [-rx, rx] x [-ry, ry] (pixels of the second image relative to the
// first). Label ids enumerate it row-major: id = (dy + ry) * (2 rx + 1) + (dx + rx).
struct SearchWindow {
  int rx = 200;
  int ry = 100;

  SearchWindow() = default;
  SearchWindow(int half_width, int half_height) : rx(half_width), ry(half_height) {}
  // The paper's 400x200 window at KITTI's 1242 px width, scaled linearly with the image width
  // (so a half-resolution pipeline searches the same physical range). At least 1x1 half-size.
  static SearchWindow forImageWidth(int width);

  int labelsX() const { return 2 * rx + 1; }
  int labelsY() const { return 2 * ry + 1; }
  int numLabels() const { return labelsX() * labelsY(); }
  int32_t label(int dx, int dy) const { return (dy + ry) * labelsX() + (dx + rx); }
  int dx(int32_t label) const { return label % labelsX() - rx; }
  int dy(int32_t label) const { return label / labelsX() - ry; }
  bool contains(int dx, int dy) const { return dx >= -rx && dx <= rx && dy >= -ry && dy <= ry; }
};

// K (label, score) pairs per pixel, best first. A pixel may hold fewer than K (count < k) when
// fewer displacements land inside the second image; unused slots have label -1.
class TopKMatches {
 public:
  TopKMatches() = default;
  TopKMatches(int width, int height, int k, const SearchWindow& window);

  int width() const { return width_; }
  int height() const { return height_; }
  int k() const { return k_; }
  const SearchWindow& window() const { return window_; }
  bool empty() const { return width_ == 0 || height_ == 0; }

  int count(int x, int y) const { return counts_[index(x, y)]; }
  const int32_t* labels(int x, int y) const { return labels_.data() + index(x, y) * k_; }
  const float* scores(int x, int y) const { return scores_.data() + index(x, y) * k_; }
  int32_t* labels(int x, int y) { return labels_.data() + index(x, y) * k_; }
  float* scores(int x, int y) { return scores_.data() + index(x, y) * k_; }
  // Stores n <= k pairs (already sorted best first) for pixel (x, y).
  void setCount(int x, int y, int n);

  // Best label as a CV_32FC2 (dx, dy) image; pixels without any candidate get NaN.
  cv::Mat bestFlow() const;
  // Best score as CV_32F; NaN where a pixel has no candidate.
  cv::Mat bestScore() const;

 private:
  size_t index(int x, int y) const { return static_cast<size_t>(y) * width_ + x; }

  int width_ = 0;
  int height_ = 0;
  int k_ = 0;
  SearchWindow window_;
  std::vector<int32_t> labels_;
  std::vector<float> scores_;
  std::vector<uint16_t> counts_;
};

// Brute force over the whole window for the pixels of `roi` (a rectangle of the first image;
// an empty rect means the whole image). The result covers the roi only (its pixel (0,0) is
// roi.tl()). Candidates are searched in the whole second image. Throws Error on bad input.
TopKMatches exhaustiveTopK(const FeatureMap& first, const FeatureMap& second,
                           const SearchWindow& window, int k, cv::Rect roi = cv::Rect());

struct TopKSearchOptions {
  int k = 30;
  // Pyramid levels are added until the window at the coarsest level is at most this many labels
  // (there the search is exhaustive). 0 levels (exhaustive at full resolution) when the full
  // window is already that small.
  int coarsest_max_labels = 1400;
  // Candidates kept per pixel at the coarse levels (>= k; more improves recall at a linear cost).
  int coarse_k = 30;
  // Each parent label d is refined to 2d + {-r..r}^2 at the next finer level.
  int refine_radius = 1;
  // PatchMatch-style passes per coarse level (not the finest): each pixel evaluates the labels
  // of its 4-neighbours that it does not hold yet (one label-shift in the label space per pass).
  int propagation_passes = 2;
  // Random samples per pixel and pass around its current best label (radius halving from the
  // window size down to 1), which finds labels the coarser level missed. Coarse levels only.
  int random_samples = 4;
  uint64_t seed = 0x5eed;
  // The finest level is a pure function of the next coarser one, pixel by pixel, so that a
  // masked / strided query gives exactly the full search's lists on the queried pixels: every
  // pixel refines the best `refine_parents` labels of its own parent (0 = all coarse_k) and the
  // best `neighbour_parents` of the three other parents nearest to it (the neighbours stand in
  // for the propagation the finest level does not do).
  int refine_parents = 0;
  int neighbour_parents = 6;
  // Which pixels of the first image get matches: every `query_stride`-th pixel in x and y
  // (x % stride == 0 && y % stride == 0), plus every pixel where `query_mask` (CV_8U of the
  // image's size; may be empty) is non-zero. The others get count 0. Defaults: every pixel.
  // The coarse levels are always searched at full density (they are 4x and more smaller).
  int query_stride = 1;
  cv::Mat query_mask;
};

// Wall seconds of fastTopK's steps, for benchmarks: the pyramid (downsampled and quantised
// maps), the exhaustive search at the coarsest level, the levels between (refinement and
// propagation) and the finest level (or the one exhaustive search when there is no pyramid).
struct TopKTimings {
  double pyramid = 0, coarsest = 0, coarse_levels = 0, finest = 0;
  int levels = 0;  // pyramid levels above the finest
};

// Coarse-to-fine + propagation search (see the file comment). Deterministic for a given seed.
// Throws Error on bad input (including a query mask of the wrong size or type). `timings`
// (optional) receives the steps' seconds.
TopKMatches fastTopK(const FeatureMap& first, const FeatureMap& second, const SearchWindow& window,
                     const TopKSearchOptions& options = TopKSearchOptions(),
                     TopKTimings* timings = nullptr);

// How well a fast search reproduces the exhaustive one on a crop.
struct TopKRecall {
  int pixels = 0;                 // pixels of the crop compared
  double top1 = 0;                // fraction where the fast best label equals the exhaustive one
  double top1_within1 = 0;        // ... within one pixel in dx and dy
  double topk_overlap = 0;        // mean |fast top-K  intersect  exhaustive top-K| / K
  double top1_score_ratio = 0;    // mean fast best score / exhaustive best score (<= 1 if > 0)
  double exhaustive_seconds = 0;  // time of the exhaustive reference on the crop
};

// Runs exhaustiveTopK on `crop` of the first image (clipped to the image) and compares it with
// `fast` (a full-image result for the same feature maps and window). Throws Error on bad input.
TopKRecall measureRecall(const FeatureMap& first, const FeatureMap& second, const TopKMatches& fast,
                         cv::Rect crop);

}  // namespace semantic_flow
