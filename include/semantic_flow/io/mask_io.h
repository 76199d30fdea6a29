#pragma once
// Instance masks: 16-bit PNG of ids, 0 = background (KITTI's obj_map is the 8-bit variant).
#include <string>

#include <opencv2/core.hpp>

namespace semantic_flow {

// Returns CV_16U ids. Accepts 8-bit and 16-bit single-channel PNGs (an 8-bit obj_map reads
// as the same ids). Throws semantic_flow::Error on a missing or multi-channel file.
cv::Mat readInstanceMask(const std::string& path);
// Writes CV_16U (or CV_8U) ids as a 16-bit PNG.
void writeInstanceMask(const std::string& path, const cv::Mat& ids);
// KITTI obj_map: 8-bit, ids > 255 are rejected with semantic_flow::Error.
void writeObjMap(const std::string& path, const cv::Mat& ids);

}  // namespace semantic_flow
