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
  return std::move(sgmWithLeftRightCheckRules(
                       f1, f2, fwd, make_backward, cost, {cost.alternative_level_exponent}, sgm,
                       lr_tolerance_px, backward_dilation_px, levels1, levels2)
                       .front());
}

std::vector<BidirectionalSgmResult> sgmWithLeftRightCheckRules(
    const FeatureMap& f1, const FeatureMap& f2, const EpipolarSearch& fwd,
    const std::function<EpipolarSearch(const cv::Mat& footprint2)>& make_backward,
    const EpipolarCostOptions& cost, const std::vector<float>& rules, const SgmParams& sgm,
    float lr_tolerance_px, int backward_dilation_px, const std::vector<ScaledFeatures>& levels1,
    const std::vector<ScaledFeatures>& levels2) {
  std::vector<BidirectionalSgmResult> rs(rules.size());
  auto t0 = std::chrono::steady_clock::now();
  std::vector<CostVolume> forward =
      buildEpipolarCostVolumes(f1, f2, fwd, cost, rules, levels1, levels2);
  const cv::Size size2(f2.width, f2.height);
  cv::Mat footprint = cv::Mat::zeros(size2, CV_8U);
  std::vector<cv::Mat> own(rules.size());  // each rule's footprint
  for (size_t v = 0; v < rules.size(); ++v) {
    BidirectionalSgmResult& r = rs[v];
    r.forward = semiGlobalMatching(forward[v], fwd.mask, sgm);
    forward[v] = CostVolume();  // SGM is done with it
    r.sgm_valid = cv::countNonZero(r.forward.label >= 0);
    r.kept = cv::Mat(fwd.roi.size(), CV_32F, cv::Scalar(kSgmInvalidLabel));
    own[v] = forwardFootprint(fwd, r.forward.subpixel, size2, backward_dilation_px);
    footprint |= own[v];
  }
  const double forward_seconds = since(t0);
  for (BidirectionalSgmResult& r : rs) r.seconds_forward = forward_seconds;
  if (cv::countNonZero(footprint) == 0) return rs;
  // One backward search over where any rule's forward winners landed, so that its scores too
  // are shared; with one rule it is that rule's own footprint. Its line geometry (the rotation
  // fit, the label range) comes from the union.
  t0 = std::chrono::steady_clock::now();
  const EpipolarSearch bwd = make_backward(footprint);
  // Each rule's backward SGM (and the aggregation of its costs) still covers its own footprint
  // only: the union search shares the line geometry and the scores, not the SGM's region.
  // Validation and test sets (sf_run --scale 0.5, Fl-fg occ; val24 / val12b / syn6 / H4 / the
  // drive): the union as every rule's region 15.65 / 19.27 / 21.15 / 22.16 / 16.54, each rule's
  // own footprint 14.95 / 19.80 / 20.25 / 21.50 / 16.62 (the twenty-third session's separate
  // searches: 15.43 / 19.97 / 20.80 / 21.80 / 16.56).
  std::vector<cv::Mat> masks;
  if (rules.size() > 1) {
    for (const cv::Mat& m : own) masks.push_back(m(bwd.roi) & bwd.mask);
  }
  std::vector<CostVolume> backward =
      buildEpipolarCostVolumes(f2, f1, bwd, cost, rules, levels2, levels1, masks);
  for (size_t v = 0; v < rules.size(); ++v) {
    BidirectionalSgmResult& r = rs[v];
    r.backward = semiGlobalMatching(backward[v], masks.empty() ? bwd.mask : masks[v], sgm);
    backward[v] = CostVolume();
    r.backward_ran = true;
  }
  const double backward_seconds = since(t0);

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
  for (BidirectionalSgmResult& r : rs) {
    r.seconds_backward = backward_seconds;
    r.kept =
        leftRightCheck(r.forward.subpixel, r.backward.subpixel, mapping, lr_tolerance_px, &r.stats);
  }
  const double check_seconds = since(t0);
  for (BidirectionalSgmResult& r : rs) r.seconds_check = check_seconds;
  return rs;
}

}  // namespace semantic_flow
