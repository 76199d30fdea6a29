#include "semantic_flow/sgm/bidirectional_sgm.h"

#include <chrono>

#include <opencv2/imgproc.hpp>

namespace semantic_flow {
namespace {

double since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

cv::Mat forwardFootprint(const EpipolarSearch& forward, const cv::Mat& labels, cv::Size size2,
                         int dilation_px) {
  cv::Mat mask2 = cv::Mat::zeros(size2, CV_8U);
  for (int y = 0; y < labels.rows; ++y) {
    const float* l = labels.ptr<float>(y);
    for (int x = 0; x < labels.cols; ++x) {
      if (!(l[x] >= 0)) continue;
      const cv::Point2f q = forward.position(x, y, l[x]);
      const int qx = cvRound(q.x), qy = cvRound(q.y);
      if (qx >= 0 && qy >= 0 && qx < size2.width && qy < size2.height) {
        mask2.at<uchar>(qy, qx) = 255;
      }
    }
  }
  if (dilation_px > 0 && cv::countNonZero(mask2) > 0) {
    const int k = 2 * dilation_px + 1;
    cv::dilate(mask2, mask2, cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(k, k)));
  }
  return mask2;
}

BidirectionalSgmResult sgmWithLeftRightCheck(
    const FeatureMap& f1, const FeatureMap& f2, const EpipolarSearch& fwd,
    const std::function<EpipolarSearch(const cv::Mat& footprint2)>& make_backward,
    const EpipolarCostOptions& cost, const SgmParams& sgm, float lr_tolerance_px,
    int backward_dilation_px, const std::vector<ScaledFeatures>& levels1,
    const std::vector<ScaledFeatures>& levels2) {
  BidirectionalSgmResult r;
  auto t0 = std::chrono::steady_clock::now();
  r.forward = semiGlobalMatching(buildEpipolarCostVolume(f1, f2, fwd, cost, levels1, levels2),
                                 fwd.mask, sgm);
  r.sgm_valid = cv::countNonZero(r.forward.label >= 0);
  r.seconds_forward = since(t0);
  r.kept = cv::Mat(fwd.roi.size(), CV_32F, cv::Scalar(kSgmInvalidLabel));

  const cv::Mat footprint = forwardFootprint(fwd, r.forward.subpixel, cv::Size(f2.width, f2.height),
                                             backward_dilation_px);
  if (cv::countNonZero(footprint) == 0) return r;
  t0 = std::chrono::steady_clock::now();
  const EpipolarSearch bwd = make_backward(footprint);
  r.backward = semiGlobalMatching(buildEpipolarCostVolume(f2, f1, bwd, cost, levels2, levels1),
                                  bwd.mask, sgm);
  r.backward_ran = true;
  r.seconds_backward = since(t0);

  t0 = std::chrono::steady_clock::now();
  // The check works in roi coordinates of both searches.
  LeftRightMapping mapping;
  mapping.to_image2 = [&](cv::Point p, float l) {
    const cv::Point2f q = fwd.position(p.x, p.y, l);
    return cv::Point2f(q.x - bwd.roi.x, q.y - bwd.roi.y);
  };
  mapping.to_image1 = [&](cv::Point p, float l) {
    const cv::Point2f q = bwd.position(p.x, p.y, l);
    return cv::Point2f(q.x - fwd.roi.x, q.y - fwd.roi.y);
  };
  r.kept =
      leftRightCheck(r.forward.subpixel, r.backward.subpixel, mapping, lr_tolerance_px, &r.stats);
  r.seconds_check = since(t0);
  return r;
}

}  // namespace semantic_flow
