#pragma once
// Plain flow container shared by every stage boundary.
#include <opencv2/core.hpp>

namespace semantic_flow {

// Optical flow defined on the first frame's pixels, pointing into the second frame (KITTI
// convention). `flow` is CV_32FC2 (u, v) in pixels; `valid` is CV_8U, 255 where the flow is
// defined (ground truth may be sparse; estimates are usually dense).
struct FlowField {
  cv::Mat flow;
  cv::Mat valid;

  FlowField() = default;
  FlowField(cv::Mat f, cv::Mat v) : flow(std::move(f)), valid(std::move(v)) {}
  // A dense field: every pixel valid.
  static FlowField dense(const cv::Mat& f) {
    return FlowField(f, cv::Mat(f.size(), CV_8U, cv::Scalar(255)));
  }
  cv::Size size() const { return flow.size(); }
  bool empty() const { return flow.empty(); }
};

}  // namespace semantic_flow
