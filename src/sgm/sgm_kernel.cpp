#include "semantic_flow/sgm/sgm_kernel.h"

#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <sstream>
#include <string>

#include "semantic_flow/error.h"

namespace semantic_flow {

namespace {

// Path cost of a label that does not exist (d = -1, d >= D). Vector code adds P1 to it with
// saturating adds, so it stays the largest int16 and never wins a min().
constexpr int16_t kSentinel = std::numeric_limits<int16_t>::max();

// A path arrives at p from q = p - (dx, dy).
struct PathDir {
  int dx, dy;
};
// Forward raster pass (top to bottom, left to right): paths from the left and from above.
// Backward pass: the mirrored ones. The first two of each list are the 4-path set.
constexpr PathDir kForwardDirs[4] = {{1, 0}, {0, 1}, {1, 1}, {-1, 1}};
constexpr PathDir kBackwardDirs[4] = {{-1, 0}, {0, -1}, {-1, -1}, {1, -1}};

int roundUp(int v, int m) {
  return (v + m - 1) / m * m;
}

// Per-step P2 indexed by |I(p) - I(q)| (256 entries), or all P2 without a guide. Both
// implementations read the same table, so they agree bit for bit.
std::vector<int16_t> p2Table(const SgmParams& params) {
  std::vector<int16_t> lut(256, static_cast<int16_t>(params.p2));
  if (params.p2_gradient_scale > 0.f) {
    for (int g = 0; g < 256; ++g) {
      const double p2 = params.p2 / (1.0 + g / static_cast<double>(params.p2_gradient_scale));
      lut[g] = static_cast<int16_t>(std::max<double>(params.p1, std::floor(p2)));
    }
  }
  return lut;
}

void checkParams(const CostVolume& costs, const cv::Mat& valid, const SgmParams& params,
                 const cv::Mat& guide) {
  if (costs.empty()) throw Error("SGM: empty cost volume");
  if (params.paths != 4 && params.paths != 8) {
    throw Error("SGM: paths must be 4 or 8, got " + std::to_string(params.paths));
  }
  if (params.p1 < 0 || params.p2 < params.p1 || params.p2 > 8191) {
    throw Error("SGM: need 0 <= P1 <= P2 <= 8191, got P1=" + std::to_string(params.p1) +
                " P2=" + std::to_string(params.p2));
  }
  if (params.uniqueness_ratio < 0 || params.uniqueness_ratio > 99) {
    throw Error("SGM: uniqueness_ratio must be in [0, 99]");
  }
  if (!(params.p2_gradient_scale >= 0.f)) throw Error("SGM: p2_gradient_scale must be >= 0");
  const cv::Size size(costs.cols(), costs.rows());
  if (!valid.empty() && (valid.type() != CV_8UC1 || valid.size() != size)) {
    throw Error("SGM: the validity mask must be CV_8UC1 of the cost volume's size");
  }
  if (params.p2_gradient_scale > 0.f && (guide.type() != CV_8UC1 || guide.size() != size)) {
    throw Error("SGM: an adaptive P2 needs a CV_8UC1 guide image of the cost volume's size");
  }
}

// The largest cost the kernel accepts for these parameters: L_r <= maxCost + P2 must fit int16
// with room for minq + P2, and the sum over paths must fit uint16.
int maxAcceptedCost(const SgmParams& params) {
  const int by_sum = 65535 / params.paths - params.p2;
  const int by_path = 32767 - 2 * params.p2;
  return std::min(by_sum, by_path);
}

void checkCostRange(int min_cost, int max_cost, const SgmParams& params) {
  if (min_cost < 0) {
    throw Error("SGM: negative cost " + std::to_string(min_cost) + " in the volume");
  }
  const int limit = maxAcceptedCost(params);
  if (max_cost > limit) {
    std::ostringstream s;
    s << "SGM: cost " << max_cost << " too large for " << params.paths << " paths and P2 "
      << params.p2 << " (limit " << limit << "): the aggregated sum would overflow uint16";
    throw Error(s.str());
  }
}

cv::Mat validOrAll(const cv::Mat& valid, int rows, int cols) {
  return valid.empty() ? cv::Mat(rows, cols, CV_8U, cv::Scalar(255)) : valid;
}

// ------------------------------------------------------------------ scalar reference
// The textbook recursion, one path at a time, in int arithmetic:
//   L_r(p, d) = C(p, d) + min(L_r(q, d), L_r(q, d +- 1) + P1, min_k L_r(q, k) + P2) - min_k L_r(q,
//   k)
// with q = p - r, and L_r(p, d) = C(p, d) when q is outside the image or the mask.
void aggregateScalar(const CostVolume& costs, const cv::Mat& valid, const SgmParams& params,
                     const cv::Mat& guide, const std::vector<int16_t>& p2lut,
                     AggregatedVolume& out) {
  const int H = costs.rows(), W = costs.cols(), D = costs.labels();
  int cmin = 0, cmax = 0;
  for (int y = 0; y < H; ++y) {
    for (int x = 0; x < W; ++x) {
      if (!valid.at<uint8_t>(y, x)) continue;
      const int16_t* c = costs.at(y, x);
      for (int d = 0; d < D; ++d) {
        cmin = std::min<int>(cmin, c[d]);
        cmax = std::max<int>(cmax, c[d]);
      }
    }
  }
  checkCostRange(cmin, cmax, params);

  const int half = params.paths / 2;
  std::vector<PathDir> dirs(kForwardDirs, kForwardDirs + half);
  dirs.insert(dirs.end(), kBackwardDirs, kBackwardDirs + half);
  std::vector<int> rows[2] = {std::vector<int>(static_cast<size_t>(W) * D),
                              std::vector<int>(static_cast<size_t>(W) * D)};
  std::vector<int> mins[2] = {std::vector<int>(W), std::vector<int>(W)};
  for (const PathDir& r : dirs) {
    int cur = 0;
    for (int yi = 0; yi < H; ++yi) {
      const int y = r.dy >= 0 ? yi : H - 1 - yi;
      cur ^= 1;
      const int prev = cur ^ 1;
      for (int xi = 0; xi < W; ++xi) {
        const int x = r.dx >= 0 ? xi : W - 1 - xi;
        if (!valid.at<uint8_t>(y, x)) continue;
        const int qx = x - r.dx, qy = y - r.dy;
        const bool has_q = qx >= 0 && qx < W && qy >= 0 && qy < H && valid.at<uint8_t>(qy, qx);
        const int qrow = r.dy == 0 ? cur : prev;
        const int* lq = rows[qrow].data() + static_cast<size_t>(qx) * D;
        const int minq = has_q ? mins[qrow][qx] : 0;
        int p2 = params.p2;
        if (has_q && params.p2_gradient_scale > 0.f) {
          p2 = p2lut[std::abs(guide.at<uint8_t>(y, x) - guide.at<uint8_t>(qy, qx))];
        }
        const int16_t* c = costs.at(y, x);
        int* lp = rows[cur].data() + static_cast<size_t>(x) * D;
        int lmin = std::numeric_limits<int>::max();
        for (int d = 0; d < D; ++d) {
          int l = c[d];
          if (has_q) {
            int best = lq[d];
            if (d > 0) best = std::min(best, lq[d - 1] + params.p1);
            if (d + 1 < D) best = std::min(best, lq[d + 1] + params.p1);
            best = std::min(best, minq + p2);
            l += best - minq;
          }
          lp[d] = l;
          lmin = std::min(lmin, l);
        }
        mins[cur][x] = lmin;
        uint16_t* s = out.data.data() + (static_cast<size_t>(y) * W + x) * out.stride;
        for (int d = 0; d < D; ++d) s[d] = static_cast<uint16_t>(s[d] + lp[d]);
      }
    }
  }
}

// Subpixel offset of the minimum of the parabola through (d-1, a), (d, b), (d+1, c).
float parabolaOffset(int a, int b, int c) {
  const int denom = a + c - 2 * b;
  if (denom <= 0) return 0.f;
  return static_cast<float>(a - c) / (2.f * static_cast<float>(denom));
}

void finishPixel(const uint16_t* s, int D, int best, const SgmParams& params, int y, int x,
                 SgmResult& r) {
  r.label.at<int16_t>(y, x) = static_cast<int16_t>(best);
  r.min_cost.at<uint16_t>(y, x) = s[best];
  float sub = static_cast<float>(best);
  if (params.subpixel && best > 0 && best + 1 < D) {
    sub += parabolaOffset(s[best - 1], s[best], s[best + 1]);
  }
  r.subpixel.at<float>(y, x) = sub;
}

SgmResult allocateResult(int rows, int cols) {
  SgmResult r;
  r.label = cv::Mat(rows, cols, CV_16S, cv::Scalar(kSgmInvalidLabel16));
  r.subpixel = cv::Mat(rows, cols, CV_32F, cv::Scalar(kSgmInvalidLabel));
  r.min_cost = cv::Mat(rows, cols, CV_16U, cv::Scalar(0));
  return r;
}

void winnersScalar(const AggregatedVolume& v, const cv::Mat& valid, const SgmParams& params,
                   SgmResult& r) {
  const int u = params.uniqueness_ratio;
  for (int y = 0; y < v.rows; ++y) {
    for (int x = 0; x < v.cols; ++x) {
      if (!valid.at<uint8_t>(y, x)) continue;
      ++r.valid_in;
      const uint16_t* s = v.at(y, x);
      int best = 0;
      for (int d = 1; d < v.labels; ++d) {
        if (s[d] < s[best]) best = d;
      }
      bool unique = true;
      if (u > 0) {
        const int64_t limit = static_cast<int64_t>(s[best]) * 100;
        for (int d = 0; d < v.labels && unique; ++d) {
          if (std::abs(d - best) > 1 && static_cast<int64_t>(s[d]) * (100 - u) < limit) {
            unique = false;
          }
        }
      }
      if (!unique) {
        ++r.rejected_uniqueness;
        continue;
      }
      finishPixel(s, v.labels, best, params, y, x, r);
    }
  }
}

// ------------------------------------------------------------------ vector code
// Signed horizontal min / max of 8 int16 lanes with SSE4.1's unsigned minpos: x ^ 0x8000 maps
// signed order to unsigned order, x ^ 0x7FFF maps it to reversed unsigned order.
#if defined(__AVX2__)
inline int hmin128(__m128i m) {
  const __m128i flip = _mm_set1_epi16(static_cast<int16_t>(0x8000));
  return static_cast<int16_t>(_mm_extract_epi16(_mm_minpos_epu16(_mm_xor_si128(m, flip)), 0) ^
                              0x8000);
}
inline int hmax128(__m128i m) {
  const __m128i flip = _mm_set1_epi16(0x7FFF);
  return static_cast<int16_t>(_mm_extract_epi16(_mm_minpos_epu16(_mm_xor_si128(m, flip)), 0) ^
                              0x7FFF);
}
#endif

// A thin layer over the intrinsics so one template serves AVX-512BW (32 lanes) and AVX2 (16).
// Masks come back as integers with kMaskBits bits per int16 lane (movemask_epi8 gives 2).
#if defined(__AVX512BW__)
// (Halves are taken with maskz_extracti64x4 rather than castsi512_si256 / extracti64x4, whose
// GCC 12 definitions use an undefined register and trip -Wmaybe-uninitialized.)
struct IsaAvx512 {
  using V = __m512i;
  static constexpr int kLanes = 32;
  static constexpr int kMaskBits = 1;
  static V load(const void* p) { return _mm512_loadu_si512(p); }
  static void store(void* p, V v) { _mm512_storeu_si512(p, v); }
  static V set1(int v) { return _mm512_set1_epi16(static_cast<int16_t>(v)); }
  static V add(V a, V b) { return _mm512_add_epi16(a, b); }
  static V sub(V a, V b) { return _mm512_sub_epi16(a, b); }
  static V adds(V a, V b) { return _mm512_adds_epi16(a, b); }
  static V addsU(V a, V b) { return _mm512_adds_epu16(a, b); }
  static V min(V a, V b) { return _mm512_min_epi16(a, b); }
  static V max(V a, V b) { return _mm512_max_epi16(a, b); }
  static V minU(V a, V b) { return _mm512_min_epu16(a, b); }
  static V bitAnd(V a, V b) { return _mm512_and_si512(a, b); }
  static V bitOr(V a, V b) { return _mm512_or_si512(a, b); }
  static uint64_t eqMask(V a, V b) { return _mm512_cmpeq_epi16_mask(a, b); }
  static uint64_t leMaskU(V a, V b) { return _mm512_cmple_epu16_mask(a, b); }
  static int hminU(V v) {
    const __m256i m = _mm256_min_epu16(_mm512_maskz_extracti64x4_epi64(0xFF, v, 0),
                                       _mm512_maskz_extracti64x4_epi64(0xFF, v, 1));
    const __m128i m2 = _mm_min_epu16(_mm256_castsi256_si128(m), _mm256_extracti128_si256(m, 1));
    return _mm_extract_epi16(_mm_minpos_epu16(m2), 0);
  }
  static int hmax(V v) {
    const __m256i m = _mm256_max_epi16(_mm512_maskz_extracti64x4_epi64(0xFF, v, 0),
                                       _mm512_maskz_extracti64x4_epi64(0xFF, v, 1));
    return hmax128(_mm_max_epi16(_mm256_castsi256_si128(m), _mm256_extracti128_si256(m, 1)));
  }
  static int hmin(V v) {
    const __m256i m = _mm256_min_epi16(_mm512_maskz_extracti64x4_epi64(0xFF, v, 0),
                                       _mm512_maskz_extracti64x4_epi64(0xFF, v, 1));
    return hmin128(_mm_min_epi16(_mm256_castsi256_si128(m), _mm256_extracti128_si256(m, 1)));
  }
};
#endif

#if defined(__AVX2__)
struct IsaAvx2 {
  using V = __m256i;
  static constexpr int kLanes = 16;
  static constexpr int kMaskBits = 2;
  static V load(const void* p) { return _mm256_loadu_si256(static_cast<const __m256i*>(p)); }
  static void store(void* p, V v) { _mm256_storeu_si256(static_cast<__m256i*>(p), v); }
  static V set1(int v) { return _mm256_set1_epi16(static_cast<int16_t>(v)); }
  static V add(V a, V b) { return _mm256_add_epi16(a, b); }
  static V sub(V a, V b) { return _mm256_sub_epi16(a, b); }
  static V adds(V a, V b) { return _mm256_adds_epi16(a, b); }
  static V addsU(V a, V b) { return _mm256_adds_epu16(a, b); }
  static V min(V a, V b) { return _mm256_min_epi16(a, b); }
  static V max(V a, V b) { return _mm256_max_epi16(a, b); }
  static V minU(V a, V b) { return _mm256_min_epu16(a, b); }
  static V bitAnd(V a, V b) { return _mm256_and_si256(a, b); }
  static V bitOr(V a, V b) { return _mm256_or_si256(a, b); }
  static uint64_t eqMask(V a, V b) {
    return static_cast<uint32_t>(_mm256_movemask_epi8(_mm256_cmpeq_epi16(a, b)));
  }
  static uint64_t leMaskU(V a, V b) { return eqMask(_mm256_min_epu16(a, b), a); }
  static int hminU(V v) {
    const __m128i m = _mm_min_epu16(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
    return _mm_extract_epi16(_mm_minpos_epu16(m), 0);
  }
  static int hmax(V v) {
    return hmax128(_mm_max_epi16(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1)));
  }
  static int hmin(V v) {
    return hmin128(_mm_min_epi16(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1)));
  }
};
#endif

// Per-label lane tables: pad_max is INT16_MIN on real labels and kSentinel on padding (a max()
// with it forces padding lanes to the sentinel whatever the volume holds there); real_and is
// all-ones on real labels and 0 on padding (for the cost range scan).
struct LaneTables {
  std::vector<int16_t> pad_max, real_and;
  LaneTables(int labels, int stride) : pad_max(stride), real_and(stride) {
    for (int d = 0; d < stride; ++d) {
      pad_max[d] = d < labels ? std::numeric_limits<int16_t>::min() : kSentinel;
      real_and[d] = d < labels ? static_cast<int16_t>(-1) : 0;
    }
  }
};

// One raster pass over the image for kPaths paths. Each path keeps two rows of path costs
// (the row being written and the previous one; a horizontal path reads the current row). A
// pixel block holds [sentinel, L(0..stride-1), sentinel] so that the d-1 / d+1 neighbours of
// every lane are plain unaligned loads.
template <class Isa, int kPaths>
void vectorPass(const CostVolume& costs, const cv::Mat& valid, const cv::Mat& guide,
                const int16_t* p2lut, const SgmParams& params, const PathDir* dirs, bool backward,
                const LaneTables& lanes, AggregatedVolume& out, int* cmin, int* cmax) {
  using V = typename Isa::V;
  constexpr int L = Isa::kLanes;
  const int H = costs.rows(), W = costs.cols(), Dp = costs.labelStride();
  const int nvec = Dp / L;
  const size_t block = static_cast<size_t>(Dp) + 2;
  const size_t row_len = block * W;
  std::vector<int16_t> rows(static_cast<size_t>(kPaths) * 2 * row_len, kSentinel);
  std::vector<int16_t> mins(static_cast<size_t>(kPaths) * 2 * W, 0);
  const bool adaptive = params.p2_gradient_scale > 0.f;
  const V vp1 = Isa::set1(params.p1);
  V vcmax = Isa::set1(0), vcmin = Isa::set1(0);

  int cur = 0;
  for (int yi = 0; yi < H; ++yi) {
    const int y = backward ? H - 1 - yi : yi;
    cur ^= 1;
    const int prev = cur ^ 1;
    const uint8_t* vrow = valid.ptr<uint8_t>(y);
    for (int xi = 0; xi < W; ++xi) {
      const int x = backward ? W - 1 - xi : xi;
      if (!vrow[x]) continue;
      const int16_t* lq[kPaths];
      int16_t* lp[kPaths];
      int16_t* minp[kPaths];
      V vminq[kPaths], vcap[kPaths], vmin[kPaths];
      // (vminq / vcap are only read where lq[i] is set.)
      for (int i = 0; i < kPaths; ++i) {
        const int qx = x - dirs[i].dx, qy = y - dirs[i].dy;
        lp[i] = rows.data() + (static_cast<size_t>(i) * 2 + cur) * row_len + x * block + 1;
        minp[i] = mins.data() + (static_cast<size_t>(i) * 2 + cur) * W + x;
        vmin[i] = Isa::set1(kSentinel);
        vminq[i] = vcap[i] = Isa::set1(0);
        lq[i] = nullptr;
        if (qx >= 0 && qx < W && qy >= 0 && qy < H && valid.at<uint8_t>(qy, qx)) {
          const int qrow = dirs[i].dy == 0 ? cur : prev;
          lq[i] = rows.data() + (static_cast<size_t>(i) * 2 + qrow) * row_len + qx * block + 1;
          const int minq = mins[(static_cast<size_t>(i) * 2 + qrow) * W + qx];
          const int p2 = adaptive
                             ? p2lut[std::abs(guide.at<uint8_t>(y, x) - guide.at<uint8_t>(qy, qx))]
                             : params.p2;
          vminq[i] = Isa::set1(minq);
          vcap[i] = Isa::set1(minq + p2);
        }
      }
      const int16_t* c = costs.at(y, x);
      uint16_t* s = out.data.data() + (static_cast<size_t>(y) * W + x) * Dp;
      for (int k = 0; k < nvec; ++k) {
        const int o = k * L;
        const V vc = Isa::load(c + o);
        const V pad = Isa::load(lanes.pad_max.data() + o);
        if (!backward) {
          const V real = Isa::bitAnd(vc, Isa::load(lanes.real_and.data() + o));
          vcmax = Isa::max(vcmax, real);
          vcmin = Isa::min(vcmin, real);
        }
        V sum = backward ? Isa::load(s + o) : Isa::set1(0);
        for (int i = 0; i < kPaths; ++i) {
          V l = vc;
          if (lq[i]) {
            const V same = Isa::load(lq[i] + o);
            const V step =
                Isa::adds(Isa::min(Isa::load(lq[i] + o - 1), Isa::load(lq[i] + o + 1)), vp1);
            const V best = Isa::min(Isa::min(same, step), vcap[i]);
            l = Isa::add(vc, Isa::sub(best, vminq[i]));
          }
          l = Isa::max(l, pad);
          Isa::store(lp[i] + o, l);
          vmin[i] = Isa::min(vmin[i], l);
          sum = Isa::addsU(sum, l);
        }
        Isa::store(s + o, sum);
      }
      for (int i = 0; i < kPaths; ++i) *minp[i] = static_cast<int16_t>(Isa::hminU(vmin[i]));
    }
  }
  if (!backward) {
    *cmax = Isa::hmax(vcmax);
    *cmin = Isa::hmin(vcmin);
  }
}

template <class Isa>
void aggregateVector(const CostVolume& costs, const cv::Mat& valid, const SgmParams& params,
                     const cv::Mat& guide, const std::vector<int16_t>& p2lut,
                     AggregatedVolume& out) {
  const LaneTables lanes(costs.labels(), costs.labelStride());
  int cmin = 0, cmax = 0;
  if (params.paths == 8) {
    vectorPass<Isa, 4>(costs, valid, guide, p2lut.data(), params, kForwardDirs, false, lanes, out,
                       &cmin, &cmax);
  } else {
    vectorPass<Isa, 2>(costs, valid, guide, p2lut.data(), params, kForwardDirs, false, lanes, out,
                       &cmin, &cmax);
  }
  // The forward pass saw every valid cost once; refuse before the result could be used.
  checkCostRange(cmin, cmax, params);
  if (params.paths == 8) {
    vectorPass<Isa, 4>(costs, valid, guide, p2lut.data(), params, kBackwardDirs, true, lanes, out,
                       nullptr, nullptr);
  } else {
    vectorPass<Isa, 2>(costs, valid, guide, p2lut.data(), params, kBackwardDirs, true, lanes, out,
                       nullptr, nullptr);
  }
}

template <class Isa>
void winnersVector(const AggregatedVolume& v, const cv::Mat& valid, const SgmParams& params,
                   SgmResult& r) {
  using V = typename Isa::V;
  constexpr int L = Isa::kLanes;
  constexpr int B = Isa::kMaskBits;
  const int nvec = v.stride / L;
  // Padding lanes are forced to 0xFFFF so they never win; real_bits marks the real lanes.
  std::vector<uint16_t> pad_or(v.stride);
  for (int d = 0; d < v.stride; ++d) pad_or[d] = d < v.labels ? 0 : 0xFFFF;
  std::vector<uint64_t> real_bits(nvec);
  for (int k = 0; k < nvec; ++k) {
    real_bits[k] = Isa::eqMask(Isa::load(pad_or.data() + k * L), Isa::set1(0));
  }
  const int u = params.uniqueness_ratio;
  for (int y = 0; y < v.rows; ++y) {
    const uint8_t* vrow = valid.ptr<uint8_t>(y);
    for (int x = 0; x < v.cols; ++x) {
      if (!vrow[x]) continue;
      ++r.valid_in;
      const uint16_t* s = v.at(y, x);
      V vmin = Isa::set1(0xFFFF);
      for (int k = 0; k < nvec; ++k) {
        vmin = Isa::minU(vmin, Isa::bitOr(Isa::load(s + k * L), Isa::load(pad_or.data() + k * L)));
      }
      const int min_s = Isa::hminU(vmin);
      const V vbest = Isa::set1(min_s);
      int best = 0;
      for (int k = 0; k < nvec; ++k) {
        const uint64_t m = Isa::eqMask(Isa::load(s + k * L), vbest) & real_bits[k];
        if (m) {
          best = k * L + __builtin_ctzll(m) / B;
          break;
        }
      }
      if (u > 0 && min_s > 0) {
        // S * (100 - u) < S_min * 100  <=>  S <= ceil(S_min * 100 / (100 - u)) - 1.
        const int64_t thr = (static_cast<int64_t>(min_s) * 100 + (100 - u) - 1) / (100 - u) - 1;
        const V vthr = Isa::set1(static_cast<int>(std::min<int64_t>(thr, 0xFFFF)));
        bool unique = true;
        for (int k = 0; k < nvec && unique; ++k) {
          uint64_t m = Isa::leMaskU(Isa::load(s + k * L), vthr) & real_bits[k];
          for (int d = best - 1; d <= best + 1; ++d) {
            const int j = d - k * L;
            if (j >= 0 && j < L) m &= ~(((uint64_t{1} << B) - 1) << (j * B));
          }
          unique = m == 0;
        }
        if (!unique) {
          ++r.rejected_uniqueness;
          continue;
        }
      }
      finishPixel(s, v.labels, best, params, y, x, r);
    }
  }
}

enum class Resolved { Scalar, Avx2, Avx512 };

Resolved resolve(SgmImpl impl) {
  switch (impl) {
    case SgmImpl::Scalar:
      return Resolved::Scalar;
    case SgmImpl::Avx2:
#if defined(__AVX2__)
      return Resolved::Avx2;
#else
      throw Error("SGM: this build has no AVX2 code (compile with -mavx2)");
#endif
    case SgmImpl::Avx512:
#if defined(__AVX512BW__)
      return Resolved::Avx512;
#else
      throw Error(
          "SGM: this build has no AVX-512BW code (compile with -march=native on an "
          "AVX-512 machine)");
#endif
    case SgmImpl::Auto:
      break;
  }
#if defined(__AVX512BW__)
  return Resolved::Avx512;
#elif defined(__AVX2__)
  return Resolved::Avx2;
#else
  return Resolved::Scalar;
#endif
}

}  // namespace

// ------------------------------------------------------------------ public API

int16_t costFromSimilarity(float similarity) {
  if (!std::isfinite(similarity)) throw Error("costFromSimilarity: non-finite similarity");
  const float c = std::round(kCostPerUnitSimilarity * (1.f - similarity));
  return static_cast<int16_t>(std::clamp(c, 0.f, 2.f * kCostPerUnitSimilarity));
}

CostVolume::CostVolume(int rows, int cols, int labels) {
  if (rows <= 0 || cols <= 0 || labels <= 0) {
    throw Error("CostVolume: sizes must be positive, got " + std::to_string(rows) + "x" +
                std::to_string(cols) + "x" + std::to_string(labels));
  }
  if (labels > kMaxLabels) {
    throw Error("CostVolume: at most " + std::to_string(kMaxLabels) + " labels, got " +
                std::to_string(labels));
  }
  rows_ = rows;
  cols_ = cols;
  labels_ = labels;
  stride_ = roundUp(labels, kSgmLabelAlign);
  constexpr size_t kAlignElems = 64 / sizeof(int16_t);
  storage_.assign(static_cast<size_t>(rows) * cols * stride_ + kAlignElems, 0);
  const auto addr = reinterpret_cast<uintptr_t>(storage_.data());
  offset_ = ((64 - addr % 64) % 64) / sizeof(int16_t);
}

int16_t* CostVolume::data() {
  return storage_.data() + offset_;
}
const int16_t* CostVolume::data() const {
  return storage_.data() + offset_;
}

void CostVolume::fill(int16_t cost) {
  for (int y = 0; y < rows_; ++y) {
    for (int x = 0; x < cols_; ++x) std::fill_n(at(y, x), labels_, cost);
  }
}

const char* sgmVectorIsa() {
  switch (resolve(SgmImpl::Auto)) {
    case Resolved::Avx512:
      return "avx512bw";
    case Resolved::Avx2:
      return "avx2";
    case Resolved::Scalar:
      break;
  }
  return "scalar";
}

bool sgmImplAvailable(SgmImpl impl) {
  try {
    resolve(impl);
    return true;
  } catch (const Error&) {
    return false;
  }
}

AggregatedVolume aggregateCosts(const CostVolume& costs, const cv::Mat& valid_in,
                                const SgmParams& params, const cv::Mat& guide, SgmImpl impl) {
  checkParams(costs, valid_in, params, guide);
  const Resolved which = resolve(impl);
  const cv::Mat valid = validOrAll(valid_in, costs.rows(), costs.cols());
  AggregatedVolume out;
  out.rows = costs.rows();
  out.cols = costs.cols();
  out.labels = costs.labels();
  out.stride = costs.labelStride();
  out.data.assign(static_cast<size_t>(out.rows) * out.cols * out.stride, 0);
  const std::vector<int16_t> p2lut = p2Table(params);
  switch (which) {
    case Resolved::Scalar:
      aggregateScalar(costs, valid, params, guide, p2lut, out);
      break;
    case Resolved::Avx2:
#if defined(__AVX2__)
      aggregateVector<IsaAvx2>(costs, valid, params, guide, p2lut, out);
#endif
      break;
    case Resolved::Avx512:
#if defined(__AVX512BW__)
      aggregateVector<IsaAvx512>(costs, valid, params, guide, p2lut, out);
#endif
      break;
  }
  return out;
}

AggregatedVolume rawCostsAsVolume(const CostVolume& costs) {
  if (costs.empty()) throw Error("rawCostsAsVolume: empty cost volume");
  AggregatedVolume out;
  out.rows = costs.rows();
  out.cols = costs.cols();
  out.labels = costs.labels();
  out.stride = costs.labelStride();
  out.data.assign(static_cast<size_t>(out.rows) * out.cols * out.stride, 0xFFFF);
  for (int y = 0; y < out.rows; ++y) {
    for (int x = 0; x < out.cols; ++x) {
      const int16_t* c = costs.at(y, x);
      uint16_t* s = out.data.data() + (static_cast<size_t>(y) * out.cols + x) * out.stride;
      for (int d = 0; d < out.labels; ++d) {
        if (c[d] < 0) throw Error("rawCostsAsVolume: negative cost in the volume");
        s[d] = static_cast<uint16_t>(c[d]);
      }
    }
  }
  return out;
}

SgmResult selectWinners(const AggregatedVolume& volume, const cv::Mat& valid_in,
                        const SgmParams& params, SgmImpl impl) {
  if (volume.rows <= 0 || volume.cols <= 0 || volume.labels <= 0 ||
      volume.stride % kSgmLabelAlign != 0 || volume.stride < volume.labels ||
      volume.data.size() != static_cast<size_t>(volume.rows) * volume.cols * volume.stride) {
    throw Error("selectWinners: malformed aggregated volume");
  }
  if (!valid_in.empty() &&
      (valid_in.type() != CV_8UC1 || valid_in.size() != cv::Size(volume.cols, volume.rows))) {
    throw Error("selectWinners: the validity mask must be CV_8UC1 of the volume's size");
  }
  if (params.uniqueness_ratio < 0 || params.uniqueness_ratio > 99) {
    throw Error("selectWinners: uniqueness_ratio must be in [0, 99]");
  }
  const cv::Mat valid = validOrAll(valid_in, volume.rows, volume.cols);
  SgmResult r = allocateResult(volume.rows, volume.cols);
  switch (resolve(impl)) {
    case Resolved::Scalar:
      winnersScalar(volume, valid, params, r);
      break;
    case Resolved::Avx2:
#if defined(__AVX2__)
      winnersVector<IsaAvx2>(volume, valid, params, r);
#endif
      break;
    case Resolved::Avx512:
#if defined(__AVX512BW__)
      winnersVector<IsaAvx512>(volume, valid, params, r);
#endif
      break;
  }
  return r;
}

SgmResult semiGlobalMatching(const CostVolume& costs, const cv::Mat& valid, const SgmParams& params,
                             const cv::Mat& guide, SgmImpl impl) {
  return selectWinners(aggregateCosts(costs, valid, params, guide, impl), valid, params, impl);
}

cv::Mat leftRightCheck(const cv::Mat& forward, const cv::Mat& backward,
                       const LeftRightMapping& mapping, float tolerance_px, LeftRightStats* stats) {
  if (forward.type() != CV_32FC1 || backward.type() != CV_32FC1) {
    throw Error("leftRightCheck: label maps must be CV_32FC1");
  }
  if (!mapping.to_image2 || !mapping.to_image1) {
    throw Error("leftRightCheck: both mapping functions are required");
  }
  if (!(tolerance_px >= 0.f)) throw Error("leftRightCheck: tolerance must be >= 0");
  const auto is_valid = [](float l) { return std::isfinite(l) && l >= 0.f; };
  LeftRightStats st;
  cv::Mat out = forward.clone();
  const float tol2 = tolerance_px * tolerance_px;
  for (int y = 0; y < forward.rows; ++y) {
    float* row = out.ptr<float>(y);
    for (int x = 0; x < forward.cols; ++x) {
      const float l1 = row[x];
      if (!is_valid(l1)) {
        row[x] = kSgmInvalidLabel;
        continue;
      }
      ++st.checked;
      const cv::Point2f q = mapping.to_image2(cv::Point(x, y), l1);
      if (!std::isfinite(q.x) || !std::isfinite(q.y)) {
        ++st.out_of_view;
        row[x] = kSgmInvalidLabel;
        continue;
      }
      const cv::Point qi(static_cast<int>(std::lround(q.x)), static_cast<int>(std::lround(q.y)));
      if (qi.x < 0 || qi.y < 0 || qi.x >= backward.cols || qi.y >= backward.rows) {
        ++st.out_of_view;
        row[x] = kSgmInvalidLabel;
        continue;
      }
      const float l2 = backward.at<float>(qi);
      if (!is_valid(l2)) {
        ++st.no_backward;
        row[x] = kSgmInvalidLabel;
        continue;
      }
      // Rounding q to qi moved the start of the way back by (qi - q); the backward map is
      // locally a translation, so the round trip should end at p1 + (qi - q).
      const cv::Point2f back = mapping.to_image1(qi, l2);
      const float dx = back.x - (static_cast<float>(x) + static_cast<float>(qi.x) - q.x);
      const float dy = back.y - (static_cast<float>(y) + static_cast<float>(qi.y) - q.y);
      if (!(dx * dx + dy * dy <= tol2)) {
        ++st.inconsistent;
        row[x] = kSgmInvalidLabel;
      }
    }
  }
  if (stats) *stats = st;
  return out;
}

}  // namespace semantic_flow
