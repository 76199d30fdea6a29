// Tests of the generic SGM kernel: smoothing behaviour on hand-made cost volumes, bit-exact
// agreement of the vector code with the scalar reference, the validity mask, and the
// left-right check. DISABLED_Benchmark prints timings (run with --gtest_also_run_disabled_tests
// --gtest_filter='*Benchmark*').
#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

#include "semantic_flow/error.h"
#include "semantic_flow/sgm/sgm_kernel.h"

namespace semantic_flow {
namespace {

std::vector<SgmImpl> vectorImpls() {
  std::vector<SgmImpl> impls;
  if (sgmImplAvailable(SgmImpl::Avx2)) impls.push_back(SgmImpl::Avx2);
  if (sgmImplAvailable(SgmImpl::Avx512)) impls.push_back(SgmImpl::Avx512);
  return impls;
}

// A V-shaped cost around `label`: |d - label| * slope, capped.
void vCost(int16_t* c, int labels, int label, int slope, int cap) {
  for (int d = 0; d < labels; ++d)
    c[d] = static_cast<int16_t>(std::min(cap, std::abs(d - label) * slope));
}

int countWrong(const cv::Mat& label, const cv::Mat& truth) {
  int wrong = 0;
  for (int y = 0; y < label.rows; ++y) {
    for (int x = 0; x < label.cols; ++x)
      wrong += label.at<int16_t>(y, x) != truth.at<int16_t>(y, x);
  }
  return wrong;
}

TEST(SgmKernel, RecoversNoisyStepWhereWinnerTakeAllFails) {
  const int H = 40, W = 60, D = 16;
  CostVolume costs(H, W, D);
  cv::Mat truth(H, W, CV_16S);
  std::mt19937 rng(7);
  std::uniform_int_distribution<int> label_dist(0, D - 1);
  std::bernoulli_distribution noisy(0.12);
  int noise_pixels = 0;
  for (int y = 0; y < H; ++y) {
    for (int x = 0; x < W; ++x) {
      const int gt = x < W / 2 ? 3 : 11;
      truth.at<int16_t>(y, x) = static_cast<int16_t>(gt);
      int16_t* c = costs.at(y, x);
      vCost(c, D, gt, 20, 200);
      // (Not on the two columns at the step: a pixel there whose data votes for the other side
      // merely moves the edge, which SGM may legitimately accept.)
      const bool at_step = x == W / 2 - 1 || x == W / 2;
      if (noisy(rng) && !at_step) {
        // A spurious perfect match at least 3 labels away (a jump, not a slant); the true label
        // is still the best in its neighbourhood, 60 cost units worse than the spurious one.
        int wrong = label_dist(rng);
        if (std::abs(wrong - gt) < 3) wrong = (gt + 6) % D;
        for (int d = 0; d < D; ++d) c[d] = static_cast<int16_t>(std::min(200, c[d] + 60));
        c[wrong] = 0;
        ++noise_pixels;
      }
    }
  }
  SgmParams params;  // paper: P1 = 32, P2 = 256, 8 paths
  const SgmResult wta = selectWinners(rawCostsAsVolume(costs), cv::Mat(), params);
  EXPECT_EQ(countWrong(wta.label, truth), noise_pixels);
  EXPECT_GT(noise_pixels, H * W / 20);

  for (int paths : {4, 8}) {
    params.paths = paths;
    const SgmResult sgm = semiGlobalMatching(costs, cv::Mat(), params);
    EXPECT_EQ(countWrong(sgm.label, truth), 0) << paths << " paths";
    EXPECT_EQ(sgm.valid_in, H * W);
  }
}

TEST(SgmKernel, P2KeepsASinglePixelSpikeFromJumping) {
  const int H = 21, W = 21, D = 16;
  CostVolume costs(H, W, D);
  for (int y = 0; y < H; ++y) {
    for (int x = 0; x < W; ++x) {
      int16_t* c = costs.at(y, x);
      std::fill_n(c, D, static_cast<int16_t>(100));
      c[5] = 0;
    }
  }
  // The spike prefers label 12 by 200 cost units -- less than one jump (P2 = 256) per path.
  int16_t* spike = costs.at(10, 10);
  std::fill_n(spike, D, static_cast<int16_t>(200));
  spike[12] = 0;

  SgmParams params;
  const SgmResult smooth = semiGlobalMatching(costs, cv::Mat(), params);
  EXPECT_EQ(smooth.label.at<int16_t>(10, 10), 5);
  // Winner-take-all follows the spike, and so does SGM with a jump cheaper than the cost gain.
  EXPECT_EQ(selectWinners(rawCostsAsVolume(costs), cv::Mat(), params).label.at<int16_t>(10, 10),
            12);
  params.p1 = 4;
  params.p2 = 8;
  EXPECT_EQ(semiGlobalMatching(costs, cv::Mat(), params).label.at<int16_t>(10, 10), 12);
}

// Random volume with garbage (even negative) padding lanes, which the kernel must ignore.
CostVolume randomVolume(int H, int W, int D, int max_cost, std::mt19937& rng) {
  CostVolume costs(H, W, D);
  std::uniform_int_distribution<int> cost(0, max_cost), garbage(-32768, 32767);
  std::uniform_int_distribution<int> center(0, D - 1);
  for (int y = 0; y < H; ++y) {
    for (int x = 0; x < W; ++x) {
      int16_t* c = costs.at(y, x);
      // Mix structure (a V around a random-walk label) with noise so paths see real minima.
      const int m = center(rng);
      for (int d = 0; d < D; ++d) {
        c[d] = static_cast<int16_t>(std::min(max_cost, std::abs(d - m) * 7 + cost(rng) / 4));
      }
      for (int d = D; d < costs.labelStride(); ++d) c[d] = static_cast<int16_t>(garbage(rng));
    }
  }
  return costs;
}

TEST(SgmKernel, VectorCodeEqualsScalarReferenceExactly) {
  const std::vector<SgmImpl> impls = vectorImpls();
  if (impls.empty()) GTEST_SKIP() << "no vector code in this build";
  std::mt19937 rng(42);
  struct Case {
    int H, W, D, paths, uniqueness;
    float p2_scale;
  };
  const Case cases[] = {{17, 23, 37, 8, 0, 0.f}, {31, 19, 64, 4, 10, 0.f}, {9, 41, 5, 8, 15, 6.f},
                        {25, 25, 96, 8, 5, 3.f}, {1, 50, 33, 4, 0, 0.f},   {12, 1, 16, 8, 0, 0.f}};
  for (const Case& cs : cases) {
    CostVolume costs = randomVolume(cs.H, cs.W, cs.D, 900, rng);
    cv::Mat valid(cs.H, cs.W, CV_8U), guide(cs.H, cs.W, CV_8U);
    cv::randu(guide, 0, 256);
    for (int y = 0; y < cs.H; ++y) {
      for (int x = 0; x < cs.W; ++x) valid.at<uint8_t>(y, x) = (rng() % 5) ? 255 : 0;
    }
    SgmParams params;
    params.paths = cs.paths;
    params.uniqueness_ratio = cs.uniqueness;
    params.p2_gradient_scale = cs.p2_scale;
    const AggregatedVolume ref = aggregateCosts(costs, valid, params, guide, SgmImpl::Scalar);
    const SgmResult ref_w = selectWinners(ref, valid, params, SgmImpl::Scalar);
    for (SgmImpl impl : impls) {
      const AggregatedVolume s = aggregateCosts(costs, valid, params, guide, impl);
      int mismatches = 0;
      for (int y = 0; y < cs.H; ++y) {
        for (int x = 0; x < cs.W; ++x) {
          if (!valid.at<uint8_t>(y, x)) continue;
          for (int d = 0; d < cs.D; ++d) mismatches += s.at(y, x)[d] != ref.at(y, x)[d];
        }
      }
      EXPECT_EQ(mismatches, 0) << cs.H << "x" << cs.W << "x" << cs.D;
      const SgmResult w = selectWinners(s, valid, params, impl);
      EXPECT_EQ(cv::norm(w.label, ref_w.label, cv::NORM_INF), 0);
      EXPECT_EQ(cv::norm(w.subpixel, ref_w.subpixel, cv::NORM_INF), 0);
      EXPECT_EQ(cv::norm(w.min_cost, ref_w.min_cost, cv::NORM_INF), 0);
      EXPECT_EQ(w.rejected_uniqueness, ref_w.rejected_uniqueness);
    }
    if (cs.uniqueness > 0) {
      EXPECT_GT(ref_w.rejected_uniqueness, 0);
    }
  }
}

TEST(SgmKernel, InvalidPixelsAreOutsideTheGraph) {
  // Paths restart at the mask exactly as at the image border: SGM on a rectangular mask equals
  // SGM on the cropped volume. Costs outside the mask are out of range and must not be read.
  std::mt19937 rng(3);
  const int H = 30, W = 40, D = 24;
  CostVolume costs = randomVolume(H, W, D, 600, rng);
  const cv::Rect roi(8, 5, 22, 20);
  cv::Mat valid(H, W, CV_8U, cv::Scalar(0));
  valid(roi).setTo(255);
  CostVolume cropped(roi.height, roi.width, D);
  for (int y = 0; y < H; ++y) {
    for (int x = 0; x < W; ++x) {
      if (roi.contains(cv::Point(x, y))) {
        std::copy_n(costs.at(y, x), D, cropped.at(y - roi.y, x - roi.x));
      } else {
        std::fill_n(costs.at(y, x), D, static_cast<int16_t>(-5 + (x % 2) * 30000));
      }
    }
  }
  for (SgmImpl impl : {SgmImpl::Scalar, SgmImpl::Auto}) {
    for (int paths : {4, 8}) {
      SgmParams params;
      params.paths = paths;
      const SgmResult full = semiGlobalMatching(costs, valid, params, cv::Mat(), impl);
      const SgmResult crop = semiGlobalMatching(cropped, cv::Mat(), params, cv::Mat(), impl);
      EXPECT_EQ(full.valid_in, roi.area());
      EXPECT_EQ(cv::norm(full.subpixel(roi), crop.subpixel, cv::NORM_INF), 0);
      EXPECT_EQ(cv::norm(full.min_cost(roi), crop.min_cost, cv::NORM_INF), 0);
      cv::Mat outside = full.label.clone();
      outside(roi).setTo(kSgmInvalidLabel16);
      EXPECT_EQ(cv::countNonZero(outside != kSgmInvalidLabel16), 0);
    }
  }
  // Without the mask the out-of-range costs are refused with a clear error.
  EXPECT_THROW(semiGlobalMatching(costs, cv::Mat(), SgmParams()), Error);
}

TEST(SgmKernel, SubpixelParabolaAndUniqueness) {
  // Two independent pixels (the middle one is masked out, so no path links them).
  CostVolume costs(1, 3, 12);
  cv::Mat valid(1, 3, CV_8U, cv::Scalar(255));
  valid.at<uint8_t>(0, 1) = 0;
  for (int d = 0; d < 12; ++d) {
    costs.at(0, 0)[d] = static_cast<int16_t>(std::lround(10.0 * (d - 5.3) * (d - 5.3)));
  }
  // Two equally good, distant minima: ambiguous.
  std::fill_n(costs.at(0, 2), 12, static_cast<int16_t>(300));
  costs.at(0, 2)[2] = 10;
  costs.at(0, 2)[9] = 10;
  SgmParams params;
  params.uniqueness_ratio = 10;
  for (SgmImpl impl : {SgmImpl::Scalar, SgmImpl::Auto}) {
    const SgmResult r = semiGlobalMatching(costs, valid, params, cv::Mat(), impl);
    EXPECT_EQ(r.label.at<int16_t>(0, 0), 5);
    EXPECT_NEAR(r.subpixel.at<float>(0, 0), 5.3f, 0.05f);
    EXPECT_EQ(r.label.at<int16_t>(0, 2), kSgmInvalidLabel16);
    EXPECT_EQ(r.subpixel.at<float>(0, 2), kSgmInvalidLabel);
    EXPECT_EQ(r.rejected_uniqueness, 1);
    EXPECT_EQ(r.valid_in, 2);
  }
  params.uniqueness_ratio = 0;
  EXPECT_EQ(semiGlobalMatching(costs, valid, params).label.at<int16_t>(0, 2), 2);
}

TEST(SgmKernel, RejectsBadInput) {
  CostVolume costs(4, 4, 8);
  SgmParams params;
  params.paths = 6;
  EXPECT_THROW(aggregateCosts(costs, cv::Mat(), params), Error);
  params = SgmParams();
  params.p1 = 300;  // > P2
  EXPECT_THROW(aggregateCosts(costs, cv::Mat(), params), Error);
  params = SgmParams();
  EXPECT_THROW(aggregateCosts(costs, cv::Mat(3, 4, CV_8U, cv::Scalar(255)), params), Error);
  params.p2_gradient_scale = 4.f;  // needs a guide
  EXPECT_THROW(aggregateCosts(costs, cv::Mat(), params), Error);
  params = SgmParams();
  for (SgmImpl impl : {SgmImpl::Scalar, SgmImpl::Auto}) {
    costs.fill(8000);  // 8 * (8000 + 256) > 65535
    EXPECT_THROW(aggregateCosts(costs, cv::Mat(), params, cv::Mat(), impl), Error);
    costs.fill(7935);  // the exact limit
    EXPECT_NO_THROW(aggregateCosts(costs, cv::Mat(), params, cv::Mat(), impl));
    costs.at(2, 2)[3] = -1;
    EXPECT_THROW(aggregateCosts(costs, cv::Mat(), params, cv::Mat(), impl), Error);
  }
  EXPECT_THROW(CostVolume(0, 4, 8), Error);
  EXPECT_THROW(CostVolume(4, 4, CostVolume::kMaxLabels + 1), Error);
  EXPECT_EQ(costFromSimilarity(1.f), 0);
  EXPECT_EQ(costFromSimilarity(-1.f), 256);
  EXPECT_EQ(costFromSimilarity(0.75f), 32);  // P1 = a similarity difference of 0.25
  EXPECT_EQ(costFromSimilarity(-3.f), 256);
}

TEST(SgmKernel, LeftRightCheckInvalidatesAnOccludedBand) {
  // Stereo-like labels: pixel x of image 1 with disparity l lands at x - l in image 2. The
  // background (disparity 4.3) is covered in image 2 by an object at x1 in [30, 40) (disparity
  // 10), which lands on x2 in [20, 30): background pixels of image 1 landing there are occluded.
  const int H = 5, W = 60;
  cv::Mat fwd(H, W, CV_32F), bwd(H, W, CV_32F);
  for (int y = 0; y < H; ++y) {
    for (int x = 0; x < W; ++x) {
      fwd.at<float>(y, x) = (x >= 30 && x < 40) ? 10.f : 4.3f;
      bwd.at<float>(y, x) = (x >= 20 && x < 30) ? 10.f : 4.3f;
    }
  }
  fwd.at<float>(2, 50) = kSgmInvalidLabel;      // already invalid: stays so, not counted
  bwd.at<float>(3, 50 - 4) = kSgmInvalidLabel;  // the backward label is missing there
  LeftRightMapping map;
  map.to_image2 = [](cv::Point p, float l) {
    return cv::Point2f(p.x - l, static_cast<float>(p.y));
  };
  map.to_image1 = [](cv::Point q, float l) {
    return cv::Point2f(q.x + l, static_cast<float>(q.y));
  };
  LeftRightStats st;
  const cv::Mat out = leftRightCheck(fwd, bwd, map, 0.5f, &st);
  for (int y = 0; y < H; ++y) {
    for (int x = 0; x < W; ++x) {
      const bool occluded = x >= 24 && x < 30;
      const bool out_of_view = x < 4;  // x - 4.3 rounds below 0
      const bool missing = (y == 2 && x == 50) || (y == 3 && x == 50);
      const bool expect_invalid = occluded || out_of_view || missing;
      EXPECT_EQ(out.at<float>(y, x) == kSgmInvalidLabel, expect_invalid) << x << "," << y;
      if (!expect_invalid) {
        EXPECT_EQ(out.at<float>(y, x), fwd.at<float>(y, x));
      }
    }
  }
  EXPECT_EQ(st.checked, H * W - 1);
  EXPECT_EQ(st.out_of_view, H * 4);
  EXPECT_EQ(st.inconsistent, H * 6);
  EXPECT_EQ(st.no_backward, 1);
  EXPECT_EQ(st.kept(), H * W - 1 - H * 10 - 1);
  EXPECT_THROW(leftRightCheck(fwd, bwd, LeftRightMapping(), 1.f), Error);
}

TEST(SgmKernel, DISABLED_Benchmark) {
  // KITTI-sized volume; prints milliseconds per call (no assertion on time).
  const int H = 375, W = 1242;
  std::printf("SGM kernel benchmark, %dx%d, vector ISA %s\n", W, H, sgmVectorIsa());
  std::mt19937 rng(1);
  for (int D : {64, 128}) {
    CostVolume costs = randomVolume(H, W, D, 256, rng);
    for (int paths : {4, 8}) {
      SgmParams params;
      params.paths = paths;
      std::vector<SgmImpl> impls = vectorImpls();
      if (D == 64) impls.insert(impls.begin(), SgmImpl::Scalar);
      for (SgmImpl impl : impls) {
        const char* name = impl == SgmImpl::Scalar ? "scalar"
                           : impl == SgmImpl::Avx2 ? "avx2"
                                                   : "avx512bw";
        double best_agg = 1e9, best_wta = 1e9;
        const int reps = impl == SgmImpl::Scalar ? 1 : 3;
        for (int rep = 0; rep < reps; ++rep) {
          const auto t0 = std::chrono::steady_clock::now();
          const AggregatedVolume s = aggregateCosts(costs, cv::Mat(), params, cv::Mat(), impl);
          const auto t1 = std::chrono::steady_clock::now();
          const SgmResult r = selectWinners(s, cv::Mat(), params, impl);
          const auto t2 = std::chrono::steady_clock::now();
          best_agg = std::min(best_agg, std::chrono::duration<double, std::milli>(t1 - t0).count());
          best_wta = std::min(best_wta, std::chrono::duration<double, std::milli>(t2 - t1).count());
          ASSERT_EQ(r.valid_in, H * W);
        }
        std::printf("  D=%3d paths=%d %-9s aggregate %7.1f ms  winners %6.1f ms\n", D, paths, name,
                    best_agg, best_wta);
      }
    }
  }
}

}  // namespace
}  // namespace semantic_flow
