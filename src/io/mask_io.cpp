#include "semantic_flow/io/mask_io.h"

#include <filesystem>

#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace {

// Converts 8-bit, 16-bit or 32-bit signed single-channel ids to CV_16U, rejecting values the
// 16-bit file cannot hold (rather than letting saturate_cast clip them silently).
cv::Mat toIds16(const cv::Mat& ids, const std::string& path) {
  if (ids.empty()) throw Error("cannot write an empty mask to " + path);
  if (ids.channels() != 1) throw Error("mask must be single-channel to write " + path);
  if (ids.depth() == CV_16U) return ids;
  if (ids.depth() == CV_8U) {
    cv::Mat out;
    ids.convertTo(out, CV_16U);
    return out;
  }
  if (ids.depth() == CV_32S) {
    double lo = 0, hi = 0;
    cv::minMaxLoc(ids, &lo, &hi);
    if (lo < 0 || hi > 65535) throw Error("mask ids out of the 16-bit range for " + path);
    cv::Mat out;
    ids.convertTo(out, CV_16U);
    return out;
  }
  throw Error("mask must be CV_8U, CV_16U or CV_32S to write " + path);
}

void writePng(const std::string& path, const cv::Mat& img) {
  bool ok = false;
  try {
    ok = cv::imwrite(path, img);
  } catch (const cv::Exception& e) {
    throw Error("cannot write mask " + path + ": " + e.what());
  }
  if (!ok) throw Error("cannot write mask " + path);
}

}  // namespace

cv::Mat readInstanceMask(const std::string& path) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) throw Error("mask file not found: " + path);
  cv::Mat img;
  try {
    img = cv::imread(path, cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception& e) {
    throw Error("cannot decode mask " + path + ": " + e.what());
  }
  if (img.empty()) throw Error("cannot decode mask (unreadable or truncated): " + path);
  if (img.channels() != 1) {
    throw Error("mask must be a single-channel PNG: " + path + " has " +
                std::to_string(img.channels()) + " channels");
  }
  if (img.depth() == CV_16U) return img;
  if (img.depth() == CV_8U) {
    cv::Mat ids;
    img.convertTo(ids, CV_16U);
    return ids;
  }
  throw Error("mask must be 8- or 16-bit: " + path);
}

void writeInstanceMask(const std::string& path, const cv::Mat& ids) {
  writePng(path, toIds16(ids, path));
}

void writeObjMap(const std::string& path, const cv::Mat& ids) {
  const cv::Mat ids16 = toIds16(ids, path);
  double hi = 0;
  cv::minMaxLoc(ids16, nullptr, &hi);
  if (hi > 255) {
    throw Error("obj_map is 8-bit: id " + std::to_string(static_cast<int>(hi)) + " does not fit (" +
                path + ")");
  }
  cv::Mat ids8;
  ids16.convertTo(ids8, CV_8U);
  writePng(path, ids8);
}

}  // namespace semantic_flow
