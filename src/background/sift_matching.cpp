// See sift_matching.h. Its own file because Eigen's float matrix product, inlined with
// -march=native, makes GCC 12 report -Wmaybe-uninitialized inside its own AVX-512 intrinsics
// (avx512fintrin.h, a false positive); the warning is silenced for this file only.
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

#include "semantic_flow/background/sift_matching.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include <Eigen/Core>
#include <opencv2/core/utility.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/image_conversion.h"

namespace semantic_flow {

namespace {

// True when every value is an integer in [0, 255] (cv::SIFT's descriptors are, stored as float).
bool integralBytes(const cv::Mat& d) {
  for (int r = 0; r < d.rows; ++r) {
    const float* v = d.ptr<float>(r);
    for (int c = 0; c < d.cols; ++c) {
      if (!(v[c] >= 0.f && v[c] <= 255.f) || v[c] != std::floor(v[c])) return false;
    }
  }
  return true;
}

}  // namespace

std::vector<cv::DMatch> ratioTestMatches(const cv::Mat& d1, const cv::Mat& d2, float ratio) {
  if (d1.type() != CV_32F || d2.type() != CV_32F ||
      (d1.cols != d2.cols && !d1.empty() && !d2.empty())) {
    throw Error("ratioTestMatches: descriptors must be CV_32F rows of one length");
  }
  std::vector<cv::DMatch> out;
  if (d1.rows < 1 || d2.rows < 2) return out;
  // Longer byte vectors could reach 2^24 and round in float: those go the brute-force way too.
  if (d1.cols > 128 || !integralBytes(d1) || !integralBytes(d2)) {
    std::vector<std::vector<cv::DMatch>> knn;
    cv::BFMatcher(cv::NORM_L2).knnMatch(d1, d2, knn, 2);
    for (const auto& m : knn) {
      if (m.size() == 2 && !(m[0].distance > ratio * m[1].distance)) out.push_back(m[0]);
    }
    return out;
  }
  // |a - b|^2 = |a|^2 + |b|^2 - 2 a.b over byte-valued vectors of at most 128 values: every
  // product, partial sum and the result are integers below 2^24, which float holds exactly in
  // any summation order (so does the sum cv::BFMatcher forms); the distances, their square roots
  // and the ratio test are then bit for bit BFMatcher's, from one matrix product per block of
  // rows instead of a pairwise loop.
  using Rows = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  const auto toRows = [](const cv::Mat& d) {
    Rows m(d.rows, d.cols);
    for (int r = 0; r < d.rows; ++r) {
      const float* v = d.ptr<float>(r);
      for (int c = 0; c < d.cols; ++c) m(r, c) = v[c];
    }
    return m;
  };
  const Rows a = toRows(d1), b = toRows(d2);
  const Eigen::VectorXf nb = b.rowwise().squaredNorm();
  constexpr int kBlock = 256;
  std::vector<cv::DMatch> best(static_cast<size_t>(d1.rows));
  std::vector<uint8_t> keep(static_cast<size_t>(d1.rows), 0);
  cv::parallel_for_(cv::Range(0, (d1.rows + kBlock - 1) / kBlock), [&](const cv::Range& blocks) {
    Rows g;
    for (int blk = blocks.start; blk < blocks.end; ++blk) {
      const int r0 = blk * kBlock, n = std::min(kBlock, d1.rows - r0);
      g.noalias() = a.middleRows(r0, n) * b.transpose();
      for (int i = 0; i < n; ++i) {
        const float na = a.row(r0 + i).squaredNorm();
        // The two nearest, the lower index first among equals (BFMatcher's order).
        float e0 = std::numeric_limits<float>::infinity(), e1 = e0;
        int j0 = -1;
        for (int j = 0; j < d2.rows; ++j) {
          const float e = na + nb(j) - 2.f * g(i, j);
          if (e < e1) {
            if (e < e0) {
              e1 = e0;
              e0 = e;
              j0 = j;
            } else {
              e1 = e;
            }
          }
        }
        const float dist0 = std::sqrt(e0);
        const float dist1 = std::sqrt(e1);
        if (dist0 > ratio * dist1) continue;
        best[static_cast<size_t>(r0 + i)] = cv::DMatch(r0 + i, j0, dist0);
        keep[static_cast<size_t>(r0 + i)] = 1;
      }
    }
  });
  for (size_t i = 0; i < best.size(); ++i) {
    if (keep[i]) out.push_back(best[i]);
  }
  return out;
}

SiftKeypoints detectSift(const cv::Mat& image, int max_features) {
  if (image.empty()) throw Error("detectSift: empty image");
  if (max_features < 0) throw Error("detectSift: max_features must be >= 0");
  SiftKeypoints k;
  k.image_size = image.size();
  k.max_features = max_features;
  cv::SIFT::create(max_features)
      ->detectAndCompute(toGrey8(image), cv::noArray(), k.keypoints, k.descriptors);
  return k;
}

SiftKeypoints selectByMask(const SiftKeypoints& keys, const cv::Mat& mask) {
  if (mask.type() != CV_8UC1 || mask.size() != keys.image_size) {
    throw Error("selectByMask: the mask must be CV_8U of the keypoints' image size");
  }
  SiftKeypoints out;
  out.image_size = keys.image_size;
  out.max_features = keys.max_features;
  std::vector<int> rows;
  for (size_t i = 0; i < keys.keypoints.size(); ++i) {
    const cv::Point2f& pt = keys.keypoints[i].pt;
    const int x = std::clamp(static_cast<int>(pt.x + 0.5f), 0, mask.cols - 1);
    const int y = std::clamp(static_cast<int>(pt.y + 0.5f), 0, mask.rows - 1);
    if (!mask.at<uchar>(y, x)) continue;
    out.keypoints.push_back(keys.keypoints[i]);
    rows.push_back(static_cast<int>(i));
  }
  out.descriptors.create(static_cast<int>(rows.size()), keys.descriptors.cols,
                         keys.descriptors.type());
  for (size_t i = 0; i < rows.size(); ++i) {
    keys.descriptors.row(rows[i]).copyTo(out.descriptors.row(static_cast<int>(i)));
  }
  return out;
}

}  // namespace semantic_flow
