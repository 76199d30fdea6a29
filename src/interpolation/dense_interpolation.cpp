#include "semantic_flow/interpolation/dense_interpolation.h"

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>
#include <opencv2/ximgproc/sparse_match_interpolator.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/image_conversion.h"

namespace semantic_flow {
namespace {

struct Matches {
  std::vector<cv::Point2f> from, to;
};

// Valid pixels with finite flow, thinned on a regular grid of `step` px when needed so that
// there are at most max_matches (a grid keeps the spatial coverage the interpolator relies on).
Matches collectMatches(const FlowField& sparse, int max_matches) {
  long long total = 0;
  for (int y = 0; y < sparse.flow.rows; ++y) {
    const uchar* v = sparse.valid.ptr<uchar>(y);
    for (int x = 0; x < sparse.flow.cols; ++x) total += v[x] != 0;
  }
  int step = 1;
  while (total / (static_cast<long long>(step) * step) > max_matches) ++step;
  Matches m;
  for (int y = 0; y < sparse.flow.rows; y += step) {
    const uchar* v = sparse.valid.ptr<uchar>(y);
    const cv::Vec2f* f = sparse.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < sparse.flow.cols; x += step) {
      if (!v[x] || !std::isfinite(f[x][0]) || !std::isfinite(f[x][1])) continue;
      m.from.emplace_back(static_cast<float>(x), static_cast<float>(y));
      m.to.emplace_back(x + f[x][0], y + f[x][1]);
    }
  }
  // A grid can still overshoot by a row's worth at the limit; drop the excess evenly.
  if (static_cast<int>(m.from.size()) > max_matches) {
    Matches thinned;
    const double stride = static_cast<double>(m.from.size()) / max_matches;
    for (int i = 0; i < max_matches; ++i) {
      const size_t j = static_cast<size_t>(i * stride);
      thinned.from.push_back(m.from[j]);
      thinned.to.push_back(m.to[j]);
    }
    m = std::move(thinned);
  }
  return m;
}

// Builds the matches' sparse field back from the thinned lists (for our interpolator).
FlowField toSparse(const Matches& m, cv::Size size) {
  FlowField f(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
  for (size_t i = 0; i < m.from.size(); ++i) {
    const int x = static_cast<int>(m.from[i].x), y = static_cast<int>(m.from[i].y);
    f.flow.at<cv::Vec2f>(y, x) = cv::Vec2f(m.to[i].x - m.from[i].x, m.to[i].y - m.from[i].y);
    f.valid.at<uchar>(y, x) = 255;
  }
  return f;
}

cv::Mat ricInterpolate(const cv::Mat& bgr1, const cv::Mat& bgr2, const Matches& m,
                       const InterpolationOptions& o) {
  auto ric = cv::ximgproc::createRICInterpolator();
  // OpenCV 4.6 crashes when k exceeds the number of matches: clamp it.
  ric->setK(std::max(1, std::min(o.ric_k, static_cast<int>(m.from.size()))));
  ric->setUseGlobalSmootherFilter(o.ric_fgs_post_processing);
  cv::Mat dense;
  ric->interpolate(bgr1, m.from, bgr2, m.to, dense);
  return dense;
}

}  // namespace

FlowField densifyFlow(const cv::Mat& image1, const cv::Mat& image2, const FlowField& sparse,
                      const InterpolationOptions& options) {
  if (sparse.flow.type() != CV_32FC2 || sparse.valid.type() != CV_8UC1 ||
      sparse.valid.size() != sparse.flow.size()) {
    throw Error("densifyFlow: sparse flow must be CV_32FC2 with a CV_8U validity mask");
  }
  if (image1.size() != sparse.flow.size() || image2.size() != sparse.flow.size()) {
    throw Error("densifyFlow: image and flow sizes differ");
  }
  if (options.max_matches < kMinInterpolationMatches || options.max_matches > 32766) {
    throw Error("densifyFlow: max_matches must be in [3, 32766]");
  }
  const Matches m = collectMatches(sparse, options.max_matches);
  if (static_cast<int>(m.from.size()) < kMinInterpolationMatches) {
    throw Error("densifyFlow: " + std::to_string(m.from.size()) + " matches, at least " +
                std::to_string(kMinInterpolationMatches) + " needed");
  }
  const cv::Mat bgr1 = toBgr8(image1), bgr2 = toBgr8(image2);
  cv::Mat dense = options.method == InterpolationOptions::Method::kRic
                      ? ricInterpolate(bgr1, bgr2, m, options)
                      : epicInterpolate(bgr1, toSparse(m, sparse.flow.size()), options.epic).flow;
  if (options.variational_refinement) refineFlowVariational(image1, image2, dense, options);
  return FlowField::dense(dense);
}

void refineFlowVariational(const cv::Mat& image1, const cv::Mat& image2, cv::Mat& flow,
                           const InterpolationOptions& options) {
  if (flow.type() != CV_32FC2 || image1.size() != flow.size() || image2.size() != flow.size()) {
    throw Error("refineFlowVariational: needs a CV_32FC2 flow of the images' size");
  }
  auto refine = cv::VariationalRefinement::create();
  refine->setFixedPointIterations(options.fixed_point_iterations);
  refine->setSorIterations(options.sor_iterations);
  refine->calc(toGrey8(image1), toGrey8(image2), flow);
}

}  // namespace semantic_flow
