#pragma once
// Semi-global matching (Hirschmuller, PAMI 2008) written once, generic over the label set.
//
// The kernel never knows what a label means. The foreground stage fills the cost volume with
// "disparity d along this pixel's epipolar line", the background stage with "vz-ratio bin k";
// both then read back label indices (integer winner + parabola subpixel) and map them to flow
// themselves. Neighbouring pixels are compared label-by-label, which is exactly the SGM smoothness
// term S(d_p, d_q) of the paper (section 4.2): 0 for equal labels, P1 for |d_p - d_q| = 1, P2 for
// larger jumps.
//
// Cost units. Costs are int16 in [0, maxCost] where lower is better. The stages map the
// network's aggregated matching score s (a cosine similarity in [-1, 1], higher is better) with
// costFromSimilarity(): cost = round(kCostPerUnitSimilarity * (1 - s)), i.e. 128 cost units per
// unit of similarity, so a perfect match costs 0 and the worst 256. In those units the paper's
// lambda_1 = 32 and lambda_2 = 256 (SgmParams defaults) mean: a one-label step is allowed when
// it buys a similarity gain of 0.25, a jump must buy a gain of 2 -- the whole score range --
// i.e. a jump across a single pixel can never pay, only along a run of pixels.
//
// Memory (like OpenCV's stereosgbm.cpp, full-DP mode): the aggregated volume S (uint16, H x W x
// Dpad) plus, per path, two rows of path costs L_r. The paths coming from the left/top are run
// in a forward raster pass, those from the right/bottom in a backward pass; the full
// H x W x D x paths volume is never stored.
#include <cstdint>
#include <functional>
#include <vector>

#include <opencv2/core.hpp>

namespace semantic_flow {

// Label count padding. The vector code processes 32 int16 lanes (AVX-512) or 16 (AVX2) at a
// time; volumes are padded to a multiple of 32 labels so one layout serves both.
constexpr int kSgmLabelAlign = 32;
// Output value of invalid pixels (outside the mask, rejected by uniqueness or left-right check).
constexpr int16_t kSgmInvalidLabel16 = -1;
constexpr float kSgmInvalidLabel = -1.f;
// 128 cost units per unit of cosine similarity (see the header comment).
constexpr float kCostPerUnitSimilarity = 128.f;

// Maps a similarity score (higher is better, nominally [-1, 1]) to an SGM cost (lower is better),
// clamped to [0, 2 * kCostPerUnitSimilarity].
int16_t costFromSimilarity(float similarity);

// A cost volume C(y, x, d): rows x cols pixels, `labels` labels each, stored contiguously over
// d with a per-pixel stride of labelStride() (labels rounded up to kSgmLabelAlign). The padding
// lanes are ignored by the kernel; the whole buffer starts zeroed and 64-byte aligned.
class CostVolume {
 public:
  CostVolume() = default;
  // Throws Error for non-positive sizes or more than kMaxLabels labels.
  CostVolume(int rows, int cols, int labels);

  static constexpr int kMaxLabels = 4096;

  int rows() const { return rows_; }
  int cols() const { return cols_; }
  int labels() const { return labels_; }
  int labelStride() const { return stride_; }
  bool empty() const { return rows_ == 0; }

  // The `labels()` costs of pixel (y, x), followed by the padding lanes.
  int16_t* at(int y, int x) { return data() + (static_cast<size_t>(y) * cols_ + x) * stride_; }
  const int16_t* at(int y, int x) const {
    return data() + (static_cast<size_t>(y) * cols_ + x) * stride_;
  }
  int16_t* data();
  const int16_t* data() const;
  // Sets every label of every pixel (padding excluded) to `cost`.
  void fill(int16_t cost);

 private:
  int rows_ = 0, cols_ = 0, labels_ = 0, stride_ = 0;
  std::vector<int16_t> storage_;  // over-allocated by 64 bytes so data() can be aligned
  size_t offset_ = 0;             // elements from storage_.data() to the aligned start
};

struct SgmParams {
  // Penalties in cost units (see the header comment for the units): P1 for a one-label change
  // between neighbours, P2 for a larger one. Requires 0 <= P1 <= P2.
  int p1 = 32;
  int p2 = 256;
  // Hirschmuller's intensity-adaptive P2: with a guide image, a path step p-r -> p uses
  //   P2' = max(P1, P2 / (1 + |I(p) - I(p-r)| / p2_gradient_scale)),
  // a smooth version of his P2 / |dI| (which is undefined at dI = 0 and collapses to P1
  // already at dI = 2): jumps get cheaper across image edges, where depth edges live.
  // 0 disables it (the guide is then ignored); the default 0 keeps the paper's constant P2.
  float p2_gradient_scale = 0.f;
  // 4 (left, right, up, down) or 8 (plus the diagonals).
  int paths = 8;
  // OpenCV's uniqueness ratio in percent: a pixel is rejected when some label further than one
  // step from the winner has S * (100 - ratio) < S_min * 100. 0 disables.
  int uniqueness_ratio = 0;
  // Parabola fit through S(d-1), S(d), S(d+1) for the float labels.
  bool subpixel = true;
};

enum class SgmImpl {
  Auto,    // the widest vector code the build has (AVX-512BW, else AVX2, else scalar)
  Scalar,  // the plain reference recursion (what the tests compare against)
  Avx2,    // 16 lanes; throws Error when the build has no AVX2
  Avx512,  // 32 lanes (AVX-512BW); throws Error when the build has none
};
// Whether `impl` can run in this build.
bool sgmImplAvailable(SgmImpl impl);

// The aggregated volume S(y, x, d) = sum over paths of L_r(y, x, d), uint16, same layout as the
// cost volume (S at invalid pixels is 0 and meaningless).
struct AggregatedVolume {
  int rows = 0, cols = 0, labels = 0, stride = 0;
  std::vector<uint16_t> data;
  const uint16_t* at(int y, int x) const {
    return data.data() + (static_cast<size_t>(y) * cols + x) * stride;
  }
};

struct SgmResult {
  cv::Mat label;     // CV_16S winner label index, kSgmInvalidLabel16 where invalid
  cv::Mat subpixel;  // CV_32F refined label (== label without subpixel), kSgmInvalidLabel there
  cv::Mat min_cost;  // CV_16U aggregated cost of the winner (0 where invalid); lower = surer
  int valid_in = 0;  // pixels in the mask
  int rejected_uniqueness = 0;  // of those, rejected by the uniqueness ratio
};

// Name of the vector code SgmImpl::Auto runs in this build ("avx512bw", "avx2" or "scalar").
const char* sgmVectorIsa();

// Aggregates `costs` along params.paths paths. `valid` (CV_8U, costs' size, nonzero = pixel is
// part of the graph; empty = all pixels) removes pixels from the graph: a path that meets an
// invalid pixel restarts after it with L_r = C, as at the image border. `guide` (CV_8U, same
// size) is used only when params.p2_gradient_scale > 0. Throws Error on inconsistent sizes,
// bad parameters, negative costs, or costs so large that the sum over paths could overflow
// uint16: it needs paths * (maxCost + P2) <= 65535 (8 paths, P2 = 256: costs up to 7935).
AggregatedVolume aggregateCosts(const CostVolume& costs, const cv::Mat& valid,
                                const SgmParams& params, const cv::Mat& guide = cv::Mat(),
                                SgmImpl impl = SgmImpl::Auto);

// Winner-take-all over an aggregated volume (or any volume, for a WTA baseline via
// selectWinners(rawCostsAsVolume(...))), with uniqueness ratio and parabola subpixel.
SgmResult selectWinners(const AggregatedVolume& volume, const cv::Mat& valid,
                        const SgmParams& params, SgmImpl impl = SgmImpl::Auto);

// The raw costs as a volume, for winner-take-all without aggregation (a baseline, and tests).
AggregatedVolume rawCostsAsVolume(const CostVolume& costs);

// aggregateCosts + selectWinners.
SgmResult semiGlobalMatching(const CostVolume& costs, const cv::Mat& valid, const SgmParams& params,
                             const cv::Mat& guide = cv::Mat(), SgmImpl impl = SgmImpl::Auto);

// ------------------------------------------------------------------ left-right consistency
// The check needs two SGM results: `forward` on image 1 (costs of matching image 1's pixels into
// image 2) and `backward` on image 2 (costs of matching image 2's pixels back into image 1, each
// stage builds them with its own reverse-direction parameterisation). The kernel cannot know
// what a label means, so the caller supplies both maps as pixel positions:
//   to_image2(p1, l1): where pixel p1 of image 1 lands in image 2 with its (subpixel) label l1;
//   to_image1(p2, l2): where pixel p2 of image 2 lands in image 1 with its backward label l2.
// Foreground: l is the disparity along the pixel's epipolar line, so to_image2 is
// "rectified start point + l * line direction" (the rotation-compensated point p + u_w(p)
// moved along l'), and to_image1 the same with the reverse fundamental matrix. Background: l is a
// vz-ratio bin, mapped to a disparity by d = |p + u_w(p) - o'| * w / (1 - w) and then along the
// line through the epipole. Either lambda may read precomputed per-pixel tables.
// A pixel p1 survives when q = to_image2(p1, l1) rounds to a pixel qi inside image 2 whose
// backward label l2 is valid and to_image1(qi, l2) is within `tolerance_px` (Euclidean) of
// p1 + (qi - q) -- the rounding of q is compensated, so for stereo-like labels the test is
// exactly |l1 - l2| <= tolerance;
// otherwise it becomes kSgmInvalidLabel: occluded pixels (whose match in image 2 sees something
// else, which matches elsewhere) and pixels leaving the view fail.
struct LeftRightMapping {
  std::function<cv::Point2f(cv::Point p1, float label1)> to_image2;
  std::function<cv::Point2f(cv::Point p2, float label2)> to_image1;
};

struct LeftRightStats {
  int checked = 0;       // valid forward labels examined
  int out_of_view = 0;   // landed outside image 2
  int no_backward = 0;   // landed on an invalid backward label
  int inconsistent = 0;  // round trip further than the tolerance
  int kept() const { return checked - out_of_view - no_backward - inconsistent; }
};

// `forward` and `backward` are CV_32F label maps (SgmResult::subpixel, invalid =
// kSgmInvalidLabel or any negative value / NaN); the images may differ in size. Returns a copy
// of `forward` with the failing pixels set to kSgmInvalidLabel.
cv::Mat leftRightCheck(const cv::Mat& forward, const cv::Mat& backward,
                       const LeftRightMapping& mapping, float tolerance_px,
                       LeftRightStats* stats = nullptr);

}  // namespace semantic_flow
