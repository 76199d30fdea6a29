#include "semantic_flow/interpolation/row_envelope.h"

#include <cmath>
#include <vector>

#include "semantic_flow/error.h"

namespace semantic_flow {

namespace {

// The upper hull of the points (x[i], v[i]), x increasing (Andrew's monotone chain): indices of
// its vertices, first and last point included.
void upperHull(const std::vector<int>& x, const std::vector<double>& v, std::vector<int>& hull) {
  hull.clear();
  for (int i = 0; i < static_cast<int>(x.size()); ++i) {
    while (hull.size() >= 2) {
      const int a = hull[hull.size() - 2];
      const int b = hull.back();
      // b on or below the chord from a to i: not a vertex.
      const double cross = static_cast<double>(x[b] - x[a]) * (v[i] - v[a]) -
                           (v[b] - v[a]) * static_cast<double>(x[i] - x[a]);
      if (cross < 0) break;
      hull.pop_back();
    }
    hull.push_back(i);
  }
}

}  // namespace

void raiseRowsToEnvelope(cv::Mat& omega, const cv::Mat& mask, double sign) {
  if (omega.type() != CV_32F || mask.type() != CV_8U || omega.size() != mask.size()) {
    throw Error("raiseRowsToEnvelope: needs CV_32F omega and a CV_8U mask of its size");
  }
  std::vector<int> xs, hull;
  std::vector<double> vs;
  for (int y = 0; y < omega.rows; ++y) {
    float* w = omega.ptr<float>(y);
    const uchar* m = mask.ptr<uchar>(y);
    const auto inside = [&](int x) { return m[x] != 0 && std::isfinite(w[x]); };
    int x = 0;
    while (x < omega.cols) {
      while (x < omega.cols && !inside(x)) ++x;
      xs.clear();
      vs.clear();
      for (; x < omega.cols && inside(x); ++x) {
        xs.push_back(x);
        vs.push_back(sign * w[x]);
      }
      if (xs.size() < 3) continue;
      upperHull(xs, vs, hull);
      for (size_t h = 0; h + 1 < hull.size(); ++h) {
        const int a = hull[h], b = hull[h + 1];
        for (int i = a + 1; i < b; ++i) {
          const double t = static_cast<double>(xs[i] - xs[a]) / (xs[b] - xs[a]);
          w[xs[i]] = static_cast<float>(sign * (vs[a] + t * (vs[b] - vs[a])));
        }
      }
    }
  }
}

}  // namespace semantic_flow
