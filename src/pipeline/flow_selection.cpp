#include "semantic_flow/pipeline/flow_selection.h"

#include <cmath>
#include <cstdint>
#include <limits>

#include <opencv2/core/utility.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {

cv::Mat censusBits(const cv::Mat& grey) {
  if (grey.empty() || grey.type() != CV_8UC1) throw Error("censusBits: needs a CV_8UC1 image");
  constexpr int kRadius = 2;
  cv::Mat padded;
  cv::copyMakeBorder(grey, padded, kRadius, kRadius, kRadius, kRadius, cv::BORDER_REPLICATE);
  cv::Mat out(grey.size(), CV_32S);
  cv::parallel_for_(cv::Range(0, grey.rows), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      int32_t* o = out.ptr<int32_t>(y);
      for (int x = 0; x < grey.cols; ++x) {
        const uchar centre = padded.at<uchar>(y + kRadius, x + kRadius);
        uint32_t bits = 0;
        int k = 0;
        for (int dy = -kRadius; dy <= kRadius; ++dy) {
          const uchar* row = padded.ptr<uchar>(y + kRadius + dy) + x + kRadius;
          for (int dx = -kRadius; dx <= kRadius; ++dx) {
            if (dy == 0 && dx == 0) continue;
            if (row[dx] < centre) bits |= 1u << k;
            ++k;
          }
        }
        o[x] = static_cast<int32_t>(bits);
      }
    }
  });
  return out;
}

double meanCensusCost(const cv::Mat& census1, const cv::Mat& census2, const cv::Mat& mask,
                      const FlowField& flow, int* count) {
  if (census1.type() != CV_32S || census2.type() != CV_32S || census1.size() != census2.size()) {
    throw Error("meanCensusCost: needs two CV_32S census images of one size");
  }
  if (mask.type() != CV_8U || mask.size() != census1.size() || flow.flow.type() != CV_32FC2 ||
      flow.flow.size() != census1.size() || flow.valid.type() != CV_8U ||
      flow.valid.size() != census1.size()) {
    throw Error("meanCensusCost: mask and flow must be CV_8U / CV_32FC2 of the images' size");
  }
  double sum = 0;
  int n = 0;
  for (int y = 0; y < mask.rows; ++y) {
    const uchar* m = mask.ptr<uchar>(y);
    const uchar* v = flow.valid.ptr<uchar>(y);
    const cv::Vec2f* f = flow.flow.ptr<cv::Vec2f>(y);
    const int32_t* c1 = census1.ptr<int32_t>(y);
    for (int x = 0; x < mask.cols; ++x) {
      if (!m[x] || !v[x] || !std::isfinite(f[x][0]) || !std::isfinite(f[x][1])) continue;
      const long qx = std::lround(x + f[x][0]), qy = std::lround(y + f[x][1]);
      if (qx < 0 || qy < 0 || qx >= census2.cols || qy >= census2.rows) continue;
      const uint32_t d =
          static_cast<uint32_t>(c1[x]) ^
          static_cast<uint32_t>(census2.at<int32_t>(static_cast<int>(qy), static_cast<int>(qx)));
      sum += __builtin_popcount(d);
      ++n;
    }
  }
  if (count) *count = n;
  return n > 0 ? sum / n : std::numeric_limits<double>::quiet_NaN();
}

int selectByCensus(const cv::Mat& census1, const cv::Mat& census2, const cv::Mat& mask,
                   const std::vector<const FlowField*>& candidates, std::vector<double>* costs) {
  int best = -1;
  double best_cost = std::numeric_limits<double>::infinity();
  if (costs) costs->clear();
  for (size_t i = 0; i < candidates.size(); ++i) {
    if (!candidates[i]) throw Error("selectByCensus: null candidate");
    // An empty candidate (an object without flow) has nothing to compare.
    const double c = candidates[i]->empty()
                         ? std::numeric_limits<double>::quiet_NaN()
                         : meanCensusCost(census1, census2, mask, *candidates[i]);
    if (costs) costs->push_back(c);
    if (std::isfinite(c) && c < best_cost) {
      best_cost = c;
      best = static_cast<int>(i);
    }
  }
  return best;
}

}  // namespace semantic_flow
