#pragma once
// SIFT keypoints of one image and Lowe's ratio-test matching between two images: the
// background's F and E start from these matches (background_flow.h).
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/features2d.hpp>

namespace semantic_flow {

// One image's SIFT keypoints and descriptors, found on the whole image (no mask), so that a
// frame's keypoints serve both of its pairs (as the second image of one and the first of the
// next) and can be found beside other work. cv::SIFT keeps its best `max_features` before it
// applies a detection mask, so filtering these by the mask afterwards (selectByMask) gives what
// a masked detection would have.
struct SiftKeypoints {
  std::vector<cv::KeyPoint> keypoints;
  cv::Mat descriptors;  // CV_32F, one row per keypoint
  cv::Size image_size;  // of the image they were found on
  int max_features = 0;
  // Found on an image of this size with this setting (what a cache must match to be reused).
  bool foundWith(cv::Size size, int features) const {
    return image_size == size && max_features == features;
  }
};
// SIFT on an 8-bit grey or BGR image with at most max_features keypoints (0 = all).
SiftKeypoints detectSift(const cv::Mat& image, int max_features);
// Lowe's ratio test: for each row of d1 (CV_32F descriptors) its nearest row of d2 when that is
// nearer than `ratio` times the second nearest (L2), as cv::BFMatcher::knnMatch(k = 2) gives it;
// for byte-valued descriptors (cv::SIFT's) the same matches and distances from exact matrix
// products. Empty when d2 has fewer than two rows.
std::vector<cv::DMatch> ratioTestMatches(const cv::Mat& d1, const cv::Mat& d2, float ratio);
// The keypoints (and their descriptor rows) at whose rounded position `mask` (CV_8U, the
// keypoints' image size) is non-zero -- cv::KeyPointsFilter::runByPixelsMask's rule.
SiftKeypoints selectByMask(const SiftKeypoints& keys, const cv::Mat& mask);

}  // namespace semantic_flow
