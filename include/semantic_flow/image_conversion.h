#pragma once
// The image conversions every stage shares: the pipeline, the network and the interpolation work
// on 8-bit BGR, SIFT and the variational refinement on 8-bit grey. Accepted: 8- or 16-bit depth
// (16-bit is rescaled by 1/257, so 65535 -> 255) with 1 (grey), 3 (BGR) or 4 (BGRA) channels;
// anything else throws Error.
#include <string>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {

// 8-bit BGR (the input itself when it already is).
inline cv::Mat toBgr8(const cv::Mat& image) {
  if (image.empty()) throw Error("image conversion: empty image");
  cv::Mat img8;
  if (image.depth() == CV_8U) {
    img8 = image;
  } else if (image.depth() == CV_16U) {
    image.convertTo(img8, CV_8U, 1.0 / 257.0);
  } else {
    throw Error("image conversion: unsupported depth (images must be 8- or 16-bit)");
  }
  cv::Mat bgr;
  switch (img8.channels()) {
    case 1:
      cv::cvtColor(img8, bgr, cv::COLOR_GRAY2BGR);
      break;
    case 3:
      bgr = img8;
      break;
    case 4:
      cv::cvtColor(img8, bgr, cv::COLOR_BGRA2BGR);
      break;
    default:
      throw Error("image conversion: " + std::to_string(img8.channels()) +
                  " channels (images must have 1, 3 or 4)");
  }
  return bgr;
}

// 8-bit grey (the input itself when it already is).
inline cv::Mat toGrey8(const cv::Mat& image) {
  if (image.empty()) throw Error("image conversion: empty image");
  if (image.type() == CV_8UC1) return image;
  cv::Mat grey;
  cv::cvtColor(toBgr8(image), grey, cv::COLOR_BGR2GRAY);
  return grey;
}

}  // namespace semantic_flow
