#include "semantic_flow/eval/flow_visualization.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"

namespace semantic_flow {
namespace {

// Baker et al.'s Middlebury colour wheel (colorcode.cpp, makecolorwheel): 55 RGB colours in
// six segments red-yellow, yellow-green, green-cyan, cyan-blue, blue-magenta, magenta-red,
// sized so that perceptually similar hue steps get similar arc lengths.
using Rgb = std::array<int, 3>;
const std::vector<Rgb>& colorWheel() {
  static const std::vector<Rgb> wheel = [] {
    constexpr int RY = 15, YG = 6, GC = 4, CB = 11, BM = 13, MR = 6;
    std::vector<Rgb> w;
    for (int i = 0; i < RY; ++i) w.push_back({255, 255 * i / RY, 0});
    for (int i = 0; i < YG; ++i) w.push_back({255 - 255 * i / YG, 255, 0});
    for (int i = 0; i < GC; ++i) w.push_back({0, 255, 255 * i / GC});
    for (int i = 0; i < CB; ++i) w.push_back({0, 255 - 255 * i / CB, 255});
    for (int i = 0; i < BM; ++i) w.push_back({255 * i / BM, 0, 255});
    for (int i = 0; i < MR; ++i) w.push_back({255, 0, 255 - 255 * i / MR});
    return w;
  }();
  return wheel;
}

// The KITTI devkit's log colour map (log_colormap.h): [lower, upper) bounds of the normalised
// error and the RGB colour of each bin, blue (good) to red (bad).
constexpr float kLogColors[10][5] = {
    {0, 0.0625f, 49, 54, 149},      {0.0625f, 0.125f, 69, 117, 180},
    {0.125f, 0.25f, 116, 173, 209}, {0.25f, 0.5f, 171, 217, 233},
    {0.5f, 1, 224, 243, 248},       {1, 2, 254, 224, 144},
    {2, 4, 253, 174, 97},           {4, 8, 244, 109, 67},
    {8, 16, 215, 48, 39},           {16, 1e9f, 165, 0, 38}};

cv::Vec3b logColor(float n_err) {
  cv::Vec3b bgr(0, 0, 0);
  for (const auto& bin : kLogColors) {
    if (n_err >= bin[0] && n_err < bin[1]) {
      bgr = cv::Vec3b(static_cast<uint8_t>(bin[4]), static_cast<uint8_t>(bin[3]),
                      static_cast<uint8_t>(bin[2]));
    }
  }
  return bgr;
}

void checkSameSize(const FlowField& a, const FlowField& b, const char* what) {
  if (a.empty() || b.empty() || a.size() != b.size() || a.valid.size() != a.size() ||
      b.valid.size() != b.size()) {
    throw Error(std::string("flowErrorImage: ") + what + " sizes differ or a field is empty");
  }
}

}  // namespace

cv::Vec3b flowVectorColor(float u, float v) {
  const auto& wheel = colorWheel();
  const int ncols = static_cast<int>(wheel.size());
  const float rad = std::sqrt(u * u + v * v);
  float a = std::atan2(-v, -u) / static_cast<float>(CV_PI);  // in [-1, 1]
  // a = +1 and a = -1 are both the +x direction; Middlebury's formula maps them to the last and
  // the first wheel colour. Pin it to the first (red) so +x is red whatever the sign of zero.
  if (a >= 1.f) a = -1.f;
  const float fk = (a + 1.f) / 2.f * static_cast<float>(ncols - 1);
  const int k0 = std::clamp(static_cast<int>(fk), 0, ncols - 1);
  const int k1 = (k0 + 1) % ncols;
  const float f = fk - static_cast<float>(k0);
  cv::Vec3b bgr;
  for (int b = 0; b < 3; ++b) {
    const float col0 = wheel[k0][b] / 255.f, col1 = wheel[k1][b] / 255.f;
    float col = (1.f - f) * col0 + f * col1;
    if (rad <= 1.f) {
      col = 1.f - rad * (1.f - col);  // towards white at the centre
    } else {
      col *= 0.75f;  // out of range
    }
    bgr[2 - b] = static_cast<uint8_t>(std::clamp(255.f * col, 0.f, 255.f));
  }
  return bgr;
}

cv::Mat flowToColor(const FlowField& flow, float max_flow) {
  if (flow.empty() || flow.flow.type() != CV_32FC2 || flow.valid.type() != CV_8U ||
      flow.valid.size() != flow.size()) {
    throw Error("flowToColor: need CV_32FC2 flow with a CV_8U validity mask of the same size");
  }
  const auto usable = [&](int y, int x) {
    const cv::Vec2f f = flow.flow.at<cv::Vec2f>(y, x);
    return flow.valid.at<uint8_t>(y, x) != 0 && std::isfinite(f[0]) && std::isfinite(f[1]);
  };
  if (!(max_flow > 0.f)) {
    max_flow = 0.f;
    for (int y = 0; y < flow.flow.rows; ++y)
      for (int x = 0; x < flow.flow.cols; ++x)
        if (usable(y, x))
          max_flow =
              std::max(max_flow, static_cast<float>(cv::norm(flow.flow.at<cv::Vec2f>(y, x))));
    if (max_flow <= 0.f) max_flow = 1.f;  // all-zero flow: draw it white, not NaN
  }
  cv::Mat out(flow.size(), CV_8UC3, cv::Scalar(0, 0, 0));
  for (int y = 0; y < flow.flow.rows; ++y) {
    for (int x = 0; x < flow.flow.cols; ++x) {
      if (!usable(y, x)) continue;
      const cv::Vec2f f = flow.flow.at<cv::Vec2f>(y, x);
      out.at<cv::Vec3b>(y, x) = flowVectorColor(f[0] / max_flow, f[1] / max_flow);
    }
  }
  return out;
}

cv::Mat flowErrorImage(const FlowField& gt_occ, const FlowField& gt_noc, const FlowField& estimate,
                       int dilate_px) {
  checkSameSize(gt_occ, estimate, "ground truth and estimate");
  if (!gt_noc.empty()) checkSameSize(gt_occ, gt_noc, "the two ground truths");
  const FlowField filled = interpolateBackground(estimate);
  const int r = std::max(dilate_px, 0);
  const int w = gt_occ.size().width, h = gt_occ.size().height;
  cv::Mat out(gt_occ.size(), CV_8UC3, cv::Scalar(0, 0, 0));
  // Raster order with later pixels overwriting earlier blocks, as the devkit paints.
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      if (!gt_occ.valid.at<uint8_t>(y, x)) continue;
      const cv::Vec2f g = gt_occ.flow.at<cv::Vec2f>(y, x);
      const cv::Vec2f e = filled.flow.at<cv::Vec2f>(y, x);
      const float du = e[0] - g[0], dv = e[1] - g[1];
      const float f_err = std::sqrt(du * du + dv * dv);
      const float f_mag = std::sqrt(g[0] * g[0] + g[1] * g[1]);
      // The devkit's normalised error: 1 at 3 px or at 5 % of |gt|, whichever is smaller.
      const float n_err = std::min(f_err / 3.f, 20.f * f_err / f_mag);
      cv::Vec3b c = logColor(n_err);
      if (!gt_noc.empty() && !gt_noc.valid.at<uint8_t>(y, x)) c = c * 0.5;
      for (int yy = std::max(0, y - r); yy <= std::min(h - 1, y + r); ++yy)
        for (int xx = std::max(0, x - r); xx <= std::min(w - 1, x + r); ++xx)
          out.at<cv::Vec3b>(yy, xx) = c;
    }
  }
  return out;
}

cv::Mat flowErrorImage(const FlowField& gt, const FlowField& estimate, int dilate_px) {
  return flowErrorImage(gt, FlowField(), estimate, dilate_px);
}

}  // namespace semantic_flow
