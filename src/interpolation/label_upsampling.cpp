#include "semantic_flow/interpolation/label_upsampling.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace {

// The low-resolution sample position of output coordinate `x` (cv::resize's INTER_LINEAR),
// split into the left / top neighbour, clamped to the image, and the weight of the next one.
struct Tap {
  int i0 = 0, i1 = 0;
  float a = 0;  // weight of i1
};

Tap tapAt(int x, double ratio, int size_low) {
  const double f = (x + 0.5) * ratio - 0.5;
  const int i = static_cast<int>(std::floor(f));
  Tap t;
  t.a = static_cast<float>(f - i);
  t.i0 = std::clamp(i, 0, size_low - 1);
  t.i1 = std::clamp(i + 1, 0, size_low - 1);
  return t;
}

}  // namespace

int spreadIntoHoles(FlowField& field) {
  if (field.flow.empty() || field.flow.type() != CV_32FC2 || field.valid.type() != CV_8UC1 ||
      field.valid.size() != field.flow.size()) {
    throw Error("spreadIntoHoles: needs CV_32FC2 flow and a CV_8U valid mask of its size");
  }
  const cv::Mat holes = field.valid == 0;
  const int num_holes = cv::countNonZero(holes);
  if (num_holes == 0 || num_holes == holes.rows * holes.cols) return 0;
  // Label mode: each valid (zero) pixel of `holes` gets its own label, each hole the label of
  // its nearest valid pixel. Labels are numbered from 1 in row-major order of the valid pixels.
  cv::Mat distance, labels;
  cv::distanceTransform(holes, distance, labels, cv::DIST_L2, cv::DIST_MASK_5,
                        cv::DIST_LABEL_PIXEL);
  std::vector<cv::Vec2f> flow_of_label(1);
  flow_of_label.reserve(holes.rows * holes.cols - num_holes + 1);
  for (int y = 0; y < holes.rows; ++y) {
    const uchar* h = holes.ptr<uchar>(y);
    const cv::Vec2f* f = field.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < holes.cols; ++x)
      if (!h[x]) flow_of_label.push_back(f[x]);
  }
  for (int y = 0; y < holes.rows; ++y) {
    const uchar* h = holes.ptr<uchar>(y);
    const int* l = labels.ptr<int>(y);
    cv::Vec2f* f = field.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < holes.cols; ++x)
      if (h[x]) f[x] = flow_of_label.at(l[x]);
  }
  return num_holes;
}

LabelUpsampled upsampleWithinLabels(const cv::Mat& flow_low, const cv::Mat& labels_low,
                                    const cv::Mat& labels_high, int search_radius) {
  if (flow_low.empty() || flow_low.type() != CV_32FC2 || labels_low.type() != CV_16UC1 ||
      labels_low.size() != flow_low.size() || labels_high.empty() ||
      labels_high.type() != CV_16UC1 || search_radius < 0) {
    throw Error(
        "upsampleWithinLabels: needs CV_32FC2 flow, CV_16U labels of its size, CV_16U output "
        "labels and a search radius >= 0");
  }
  const int wl = flow_low.cols, hl = flow_low.rows;
  const cv::Size out_size = labels_high.size();
  const double rx = static_cast<double>(wl) / out_size.width;
  const double ry = static_cast<double>(hl) / out_size.height;
  std::vector<Tap> tx(out_size.width), ty(out_size.height);
  for (int x = 0; x < out_size.width; ++x) tx[x] = tapAt(x, rx, wl);
  for (int y = 0; y < out_size.height; ++y) ty[y] = tapAt(y, ry, hl);

  LabelUpsampled r;
  r.flow.create(out_size, CV_32FC2);
  r.from.create(out_size, CV_32SC2);
  for (int y = 0; y < out_size.height; ++y) {
    const Tap& v = ty[y];
    const cv::Vec2f* f0 = flow_low.ptr<cv::Vec2f>(v.i0);
    const cv::Vec2f* f1 = flow_low.ptr<cv::Vec2f>(v.i1);
    const uint16_t* l0 = labels_low.ptr<uint16_t>(v.i0);
    const uint16_t* l1 = labels_low.ptr<uint16_t>(v.i1);
    const uint16_t* want = labels_high.ptr<uint16_t>(y);
    cv::Vec2f* out = r.flow.ptr<cv::Vec2f>(y);
    cv::Vec2i* from = r.from.ptr<cv::Vec2i>(y);
    for (int x = 0; x < out_size.width; ++x) {
      const Tap& u = tx[x];
      const int xs[4] = {u.i0, u.i1, u.i0, u.i1}, ys[4] = {v.i0, v.i0, v.i1, v.i1};
      const float w[4] = {(1 - u.a) * (1 - v.a), u.a * (1 - v.a), (1 - u.a) * v.a, u.a * v.a};
      const cv::Vec2f fl[4] = {f0[u.i0], f0[u.i1], f1[u.i0], f1[u.i1]};
      const uint16_t lab[4] = {l0[u.i0], l0[u.i1], l1[u.i0], l1[u.i1]};
      cv::Vec2f sum(0, 0), all(0, 0);
      float wsum = 0;
      int best = -1, nearest = 0;
      for (int k = 0; k < 4; ++k) {
        all += w[k] * fl[k];
        if (w[k] > w[nearest]) nearest = k;
        if (lab[k] != want[x]) continue;
        sum += w[k] * fl[k];
        wsum += w[k];
        if (best < 0 || w[k] > w[best]) best = k;
      }
      if (best >= 0) {
        // Weights of (nearly) 0 can still carry the label (an exact grid position): take it.
        out[x] = wsum > 1e-6f ? sum / wsum : fl[best];
        from[x] = cv::Vec2i(xs[best], ys[best]);
        ++r.by_label;
        continue;
      }
      // None of the 2x2 has the label: the nearest low-resolution pixel that has it.
      const double cx = (x + 0.5) * rx - 0.5, cy = (y + 0.5) * ry - 0.5;
      const int ix = std::clamp(static_cast<int>(std::lround(cx)), 0, wl - 1);
      const int iy = std::clamp(static_cast<int>(std::lround(cy)), 0, hl - 1);
      double best_d = std::numeric_limits<double>::max();
      cv::Vec2i found(-1, -1);
      for (int yy = std::max(0, iy - search_radius); yy <= std::min(hl - 1, iy + search_radius);
           ++yy) {
        const uint16_t* l = labels_low.ptr<uint16_t>(yy);
        for (int xx = std::max(0, ix - search_radius); xx <= std::min(wl - 1, ix + search_radius);
             ++xx) {
          if (l[xx] != want[x]) continue;
          const double d = (xx - cx) * (xx - cx) + (yy - cy) * (yy - cy);
          if (d < best_d) {
            best_d = d;
            found = cv::Vec2i(xx, yy);
          }
        }
      }
      if (found[0] >= 0) {
        out[x] = flow_low.at<cv::Vec2f>(found[1], found[0]);
        from[x] = found;
        ++r.by_search;
      } else {
        out[x] = all;
        from[x] = cv::Vec2i(xs[nearest], ys[nearest]);
        ++r.unmatched;
      }
    }
  }
  return r;
}

}  // namespace semantic_flow
