#include "semantic_flow/eval/flow_metrics.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace {

// The devkit's thresholds (evaluate_scene_flow.cpp: ABS_THRESH 3.0, REL_THRESH 0.05, doubles).
constexpr double kAbsThresh = 3.0;
constexpr double kRelThresh = 0.05;

void checkFlow(const FlowField& f, const char* what) {
  if (f.empty()) throw Error(std::string("evaluateFlow: ") + what + " is empty");
  if (f.flow.type() != CV_32FC2 || f.valid.type() != CV_8U || f.valid.size() != f.size()) {
    throw Error(std::string("evaluateFlow: ") + what +
                " must be CV_32FC2 flow with a CV_8U validity mask of the same size");
  }
}

std::string sizeText(const cv::Size& s) {
  return std::to_string(s.width) + "x" + std::to_string(s.height);
}

// Copies row y's (u, v) from row src (both fully valid or filled).
void copyRow(cv::Mat& flow, cv::Mat& valid, int src, int dst) {
  flow.row(src).copyTo(flow.row(dst));
  valid.row(src).copyTo(valid.row(dst));
}

}  // namespace

void FlowErrorCounts::add(const FlowErrorCounts& o) {
  gt_pixels += o.gt_pixels;
  outliers += o.outliers;
  epe_sum += o.epe_sum;
  est_pixels += o.est_pixels;
}

double FlowErrorCounts::fl() const {
  return gt_pixels > 0 ? 100.0 * static_cast<double>(outliers) / static_cast<double>(gt_pixels)
                       : std::numeric_limits<double>::quiet_NaN();
}

double FlowErrorCounts::epe() const {
  return gt_pixels > 0 ? epe_sum / static_cast<double>(gt_pixels)
                       : std::numeric_limits<double>::quiet_NaN();
}

double FlowErrorCounts::density() const {
  return gt_pixels > 0 ? 100.0 * static_cast<double>(est_pixels) / static_cast<double>(gt_pixels)
                       : std::numeric_limits<double>::quiet_NaN();
}

void FlowErrorSummary::add(const FlowErrorSummary& o) {
  all.add(o.all);
  bg.add(o.bg);
  fg.add(o.fg);
}

bool isFlOutlier(float du, float dv, float gt_u, float gt_v) {
  // Float arithmetic compared against double thresholds, as the devkit's flowErrorsOutlier.
  const float f_dist = std::sqrt(du * du + dv * dv);
  const float f_mag = std::sqrt(gt_u * gt_u + gt_v * gt_v);
  return f_dist > kAbsThresh && f_dist / f_mag > kRelThresh;
}

FlowField interpolateBackground(const FlowField& estimate) {
  checkFlow(estimate, "estimate");
  const int w = estimate.size().width, h = estimate.size().height;
  // The devkit reads invalid pixels as (0, 0); start from that so stored garbage (NaN, stale
  // values) in invalid pixels can never leak into the score.
  cv::Mat flow(estimate.size(), CV_32FC2, cv::Scalar(0, 0));
  estimate.flow.copyTo(flow, estimate.valid);
  cv::Mat valid = (estimate.valid != 0);

  for (int y = 0; y < h; ++y) {
    auto* f = flow.ptr<cv::Vec2f>(y);
    auto* m = valid.ptr<uint8_t>(y);
    // Step 1: interior runs take the component-wise minimum of their two valid neighbours.
    int count = 0;
    for (int x = 0; x < w; ++x) {
      if (!m[x]) {
        ++count;
        continue;
      }
      const int x1 = x - count, x2 = x - 1;
      if (count > 0 && x1 > 0) {  // the devkit's "u1>0 && u2<width_-1" (u2 < w-1 always)
        const cv::Vec2f fill(std::min(f[x1 - 1][0], f[x2 + 1][0]),
                             std::min(f[x1 - 1][1], f[x2 + 1][1]));
        for (int xi = x1; xi <= x2; ++xi) {
          f[xi] = fill;
          m[xi] = 255;
        }
      }
      count = 0;
    }
    // Step 2: extrapolate to the left and right borders of the row.
    const uint8_t* first = std::find_if(m, m + w, [](uint8_t v) { return v != 0; });
    if (first == m + w) continue;  // no valid pixel in this row
    const int xf = static_cast<int>(first - m);
    for (int xi = 0; xi < xf; ++xi) {
      f[xi] = f[xf];
      m[xi] = 255;
    }
    int xl = w - 1;
    while (!m[xl]) --xl;
    for (int xi = xl + 1; xi < w; ++xi) {
      f[xi] = f[xl];
      m[xi] = 255;
    }
  }

  // Step 3: after the row pass every row is fully valid or fully invalid, so the devkit's
  // per-column top/bottom extrapolation is a copy of the first/last valid row.
  int yf = 0;
  while (yf < h && !valid.at<uint8_t>(yf, 0)) ++yf;
  if (yf < h) {
    for (int y = 0; y < yf; ++y) copyRow(flow, valid, yf, y);
    int yl = h - 1;
    while (!valid.at<uint8_t>(yl, 0)) --yl;
    for (int y = yl + 1; y < h; ++y) copyRow(flow, valid, yl, y);
  }
  return FlowField(flow, valid);
}

FlowErrorSummary evaluateFlow(const FlowField& gt, const FlowField& estimate,
                              const cv::Mat& obj_map) {
  checkFlow(gt, "ground truth");
  checkFlow(estimate, "estimate");
  if (gt.size() != estimate.size()) {
    throw Error("evaluateFlow: estimate is " + sizeText(estimate.size()) + " but ground truth is " +
                sizeText(gt.size()));
  }
  if (!obj_map.empty()) {
    if (obj_map.size() != gt.size() || obj_map.channels() != 1 ||
        (obj_map.depth() != CV_8U && obj_map.depth() != CV_16U)) {
      throw Error("evaluateFlow: obj_map must be single-channel CV_8U/CV_16U of size " +
                  sizeText(gt.size()));
    }
  }
  // Label 1 = foreground (devkit: O_map value != 0), 0 = background.
  cv::Mat fg = cv::Mat::zeros(gt.flow.size(), CV_8U);
  if (!obj_map.empty()) fg.setTo(1, obj_map != 0);
  const std::vector<FlowErrorCounts> by = evaluateFlowByLabel(gt, estimate, fg);
  FlowErrorSummary s;
  if (by.size() > 0) s.bg = by[0];
  if (by.size() > 1) s.fg = by[1];
  s.all = s.bg;
  s.all.add(s.fg);
  return s;
}

std::vector<FlowErrorCounts> evaluateFlowByLabel(const FlowField& gt, const FlowField& estimate,
                                                 const cv::Mat& labels) {
  checkFlow(gt, "ground truth");
  checkFlow(estimate, "estimate");
  if (gt.size() != estimate.size() || labels.size() != gt.size() || labels.type() != CV_8UC1) {
    throw Error(
        "evaluateFlowByLabel: estimate and labels (CV_8U) must have the ground truth's size " +
        sizeText(gt.size()));
  }
  const FlowField filled = interpolateBackground(estimate);
  std::vector<FlowErrorCounts> out;
  for (int y = 0; y < gt.flow.rows; ++y) {
    const auto* g = gt.flow.ptr<cv::Vec2f>(y);
    const auto* gm = gt.valid.ptr<uint8_t>(y);
    const auto* e = filled.flow.ptr<cv::Vec2f>(y);
    const auto* em = estimate.valid.ptr<uint8_t>(y);
    const auto* l = labels.ptr<uint8_t>(y);
    for (int x = 0; x < gt.flow.cols; ++x) {
      if (!gm[x]) continue;
      if (l[x] >= out.size()) out.resize(l[x] + 1u);
      const float du = g[x][0] - e[x][0], dv = g[x][1] - e[x][1];
      FlowErrorCounts& c = out[l[x]];
      ++c.gt_pixels;
      c.outliers += isFlOutlier(du, dv, g[x][0], g[x][1]) ? 1 : 0;
      c.epe_sum += std::sqrt(du * du + dv * dv);
      c.est_pixels += em[x] ? 1 : 0;
    }
  }
  return out;
}

}  // namespace semantic_flow
