#include "semantic_flow/matcher/census_descriptor.h"

#include <cmath>
#include <string>

#include <opencv2/core/utility.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {

FeatureMap censusDescriptor(const cv::Mat& image, const CensusOptions& options) {
  if (image.empty()) throw Error("censusDescriptor: empty image");
  if (image.depth() != CV_8U ||
      (image.channels() != 1 && image.channels() != 3 && image.channels() != 4)) {
    throw Error("censusDescriptor: expected an 8-bit gray, BGR or BGRA image");
  }
  const int ww = options.window_width;
  const int wh = options.window_height;
  if (ww < 1 || wh < 1 || ww % 2 == 0 || wh % 2 == 0 || ww * wh < 3) {
    throw Error("censusDescriptor: window must be odd-sized with at least 3 pixels, got " +
                std::to_string(ww) + "x" + std::to_string(wh));
  }
  cv::Mat gray;
  if (image.channels() == 1) {
    gray = image;
  } else {
    cv::cvtColor(image, gray, image.channels() == 3 ? cv::COLOR_BGR2GRAY : cv::COLOR_BGRA2GRAY);
  }
  const int rx = ww / 2, ry = wh / 2;
  cv::Mat padded;
  cv::copyMakeBorder(gray, padded, ry, ry, rx, rx, cv::BORDER_REPLICATE);

  const int bits = ww * wh - 1;
  const int dim = (bits + 15) / 16 * 16;
  const float on = 1.f / std::sqrt(static_cast<float>(bits));
  FeatureMap out(gray.cols, gray.rows, dim);
  cv::parallel_for_(cv::Range(0, gray.rows), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      for (int x = 0; x < gray.cols; ++x) {
        const uint8_t centre = padded.at<uint8_t>(y + ry, x + rx);
        float* f = out.at(x, y);
        int b = 0;
        for (int dy = 0; dy < wh; ++dy) {
          const uint8_t* row = padded.ptr<uint8_t>(y + dy) + x;
          for (int dx = 0; dx < ww; ++dx) {
            if (dy == ry && dx == rx) continue;
            f[b++] = row[dx] < centre ? on : -on;
          }
        }
      }
    }
  });
  return out;
}

}  // namespace semantic_flow
