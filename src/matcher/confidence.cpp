#include "semantic_flow/matcher/confidence.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "semantic_flow/error.h"

namespace semantic_flow {

float thresholdForFraction(std::vector<float> values, double fraction) {
  if (!(fraction > 0.0 && fraction <= 1.0)) {
    throw Error("thresholdForFraction: fraction must be in (0, 1], got " +
                std::to_string(fraction));
  }
  values.erase(
      std::remove_if(values.begin(), values.end(), [](float v) { return !std::isfinite(v); }),
      values.end());
  if (values.empty()) throw Error("thresholdForFraction: no finite confidence value");
  // The m-th largest value with m = round(fraction * n): exactly m values are >= it when the
  // values are distinct.
  const size_t n = values.size();
  const size_t m =
      std::max<size_t>(1, std::min(n, static_cast<size_t>(std::llround(fraction * n))));
  auto nth = values.begin() + static_cast<std::ptrdiff_t>(m - 1);
  std::nth_element(values.begin(), nth, values.end(), std::greater<float>());
  return *nth;
}

cv::Mat bestScoreConfidence(const TopKMatches& aggregated) {
  return aggregated.bestScore();
}

cv::Mat negativeEntropyConfidence(const TopKMatches& matches, float temperature) {
  if (!(temperature > 0.f)) throw Error("negativeEntropyConfidence: temperature must be > 0");
  cv::Mat conf(matches.height(), matches.width(), CV_32F);
  const double inv_t = 1.0 / temperature;
  for (int y = 0; y < matches.height(); ++y) {
    auto* row = conf.ptr<float>(y);
    for (int x = 0; x < matches.width(); ++x) {
      const int n = matches.count(x, y);
      if (n == 0) {
        row[x] = std::numeric_limits<float>::quiet_NaN();
        continue;
      }
      const float* s = matches.scores(x, y);
      // H = log Z - sum p z with z = (s - s_max) / T, computed without forming p twice.
      double z_sum = 0, zp_sum = 0;
      for (int i = 0; i < n; ++i) {
        const double z = (s[i] - s[0]) * inv_t;
        const double e = std::exp(z);
        z_sum += e;
        zp_sum += e * z;
      }
      row[x] = static_cast<float>(-(std::log(z_sum) - zp_sum / z_sum));
    }
  }
  return conf;
}

ConfidentMatches selectConfident(const TopKMatches& matches, const cv::Mat& confidence,
                                 float threshold) {
  if (confidence.type() != CV_32F || confidence.rows != matches.height() ||
      confidence.cols != matches.width()) {
    throw Error("selectConfident: confidence must be CV_32F of the matches' size");
  }
  ConfidentMatches out;
  cv::Mat flow = matches.bestFlow();
  cv::Mat valid(flow.size(), CV_8U, cv::Scalar(0));
  for (int y = 0; y < valid.rows; ++y) {
    const float* c = confidence.ptr<float>(y);
    auto* v = valid.ptr<uint8_t>(y);
    for (int x = 0; x < valid.cols; ++x) {
      // NaN compares false: pixels without candidates stay invalid.
      if (matches.count(x, y) > 0 && c[x] >= threshold) v[x] = 255;
    }
  }
  out.matches = FlowField(flow, valid);
  out.confidence = confidence;
  out.threshold = threshold;
  return out;
}

ConfidentMatches selectConfidentFraction(const TopKMatches& matches, const cv::Mat& confidence,
                                         double fraction) {
  if (confidence.type() != CV_32F || !confidence.isContinuous()) {
    throw Error("selectConfidentFraction: confidence must be a continuous CV_32F image");
  }
  const float* c = confidence.ptr<float>();
  const float t = thresholdForFraction(std::vector<float>(c, c + confidence.total()), fraction);
  return selectConfident(matches, confidence, t);
}

}  // namespace semantic_flow
