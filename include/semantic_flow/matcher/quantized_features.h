#pragma once
// int8 copies of FeatureMaps and their dot products, shared by the matcher's top-K search and
// the epipolar cost volumes of the SGM stages. Header-only so the inner loops inline.
//
// Why int8: a 128-d fp32 dot product is bound by its 16 zmm loads (the query and the candidate),
// not by the 8 FMAs, and a 1242x375x128 fp32 map is 238 MB, far outside the caches. Quantised to
// int8 with one scale per map, a candidate is 2 zmm loads and 2 vpdpbusd (AVX-512 VNNI), the
// map is 60 MB, and the scores are exact integers, so every search ranks them identically.
// The error of the score is below one quantisation step per element (<1 % of max |f|).
// Without VNNI in the build (SF_NATIVE=OFF on an older CPU) the same code runs as plain loops.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#if defined(__AVX512F__) && defined(__AVX512VNNI__) && defined(__AVX512BW__)
#include <immintrin.h>
#define SF_MATCH_VNNI 1
#endif

#include <opencv2/core.hpp>
#include <opencv2/core/utility.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/feature_map.h"

namespace semantic_flow {
namespace detail {

// The pixels `region` of a FeatureMap quantised to q = round(f / scale) in [-127, 127], each
// vector zero-padded to `stride` (a multiple of 64 bytes); `scale` is max |f| over the region
// / 127. One side of a dot product is stored offset to unsigned (as_unsigned: q + 128, the u8
// operand of vpdpbusd; the matcher's first image, the cost volumes' image B); the other stays
// signed and carries `offset_sum` = 128 * sum(q), which removes the offset again:
//   sum (q_a + 128) q_b - 128 sum q_b = sum q_a q_b.
// at() / offsetSum() take the full map's pixel coordinates (inside the region).
struct QuantizedMap {
  int x0 = 0, y0 = 0;  // the region's corner in the full map
  int width = 0;       // the region's size
  int height = 0;
  int stride = 0;
  float scale = 1.f;
  bool unsigned_offset = false;  // stored as q + 128 (u8)
  std::vector<uint8_t> data;     // u8 (unsigned_offset) or s8 bit patterns
  std::vector<int32_t> offset_sum;
  // Pixels whose feature had a NaN or infinite value (stored as zeros), with kMarkInvalid;
  // empty when there were none.
  std::vector<uint8_t> invalid;

  size_t index(int x, int y) const {
    return static_cast<size_t>(y - y0) * width + static_cast<size_t>(x - x0);
  }
  const uint8_t* at(int x, int y) const { return data.data() + index(x, y) * stride; }
  int32_t offsetSum(int x, int y) const { return offset_sum[index(x, y)]; }
  bool valid(int x, int y) const { return invalid.empty() || !invalid[index(x, y)]; }
};

// What quantize() does with a non-finite feature value: throw (the matcher: a network never
// gives one, so it is a bug upstream), or mark the pixel invalid (the cost volumes, whose fp32
// form gave such pixels NaN scores, i.e. "no evidence").
enum class NonFinite { kThrow, kMarkInvalid };

// max |v| over the finite values of v[0..n); *bad is set when any value is NaN or infinite.
inline float finiteAbsMax(const float* v, size_t n, bool* bad) {
  float m = 0.f;
  size_t i = 0;
#ifdef SF_MATCH_VNNI
  __m512 vmax = _mm512_setzero_ps();
  const __m512 inf = _mm512_set1_ps(INFINITY);
  __mmask16 finite_all = 0xffff;
  for (; i + 16 <= n; i += 16) {
    const __m512 a = _mm512_abs_ps(_mm512_loadu_ps(v + i));
    const __mmask16 finite = _mm512_cmp_ps_mask(a, inf, _CMP_LT_OQ);  // false for NaN and inf
    finite_all &= finite;
    vmax = _mm512_mask_max_ps(vmax, finite, vmax, a);
  }
  // Lane reductions by hand: GCC 12's _mm512_reduce_* trip -Wmaybe-uninitialized.
  alignas(64) float lanes[16];
  _mm512_store_ps(lanes, vmax);
  for (float l : lanes) m = std::max(m, l);
  if (finite_all != 0xffff) *bad = true;
#endif
  for (; i < n; ++i) {
    if (!std::isfinite(v[i])) {
      *bad = true;
    } else {
      m = std::max(m, std::fabs(v[i]));
    }
  }
  return m;
}

// dst[c] = round(src[c] * inv) (+ 128 when as_unsigned) for c < dim; returns the sum of the
// rounded values. The caller's scale keeps |round(...)| <= 127. Rounding is to nearest even
// in both paths (cvRound and vcvtps2dq under the default MXCSR), so they agree bit for bit.
inline int32_t quantizeVector(const float* src, int dim, float inv, bool as_unsigned,
                              uint8_t* dst) {
  int32_t sum = 0;
  int c = 0;
#ifdef SF_MATCH_VNNI
  const __m512 vinv = _mm512_set1_ps(inv);
  const __m512i offset = _mm512_set1_epi32(as_unsigned ? 128 : 0);
  __m512i vsum = _mm512_setzero_si512();
  for (; c + 16 <= dim; c += 16) {
    // The zero-masked forms with all lanes set: the plain ones start from an "undefined"
    // register that GCC 12 reports under -Wmaybe-uninitialized.
    const __m512i q =
        _mm512_maskz_cvtps_epi32(0xffff, _mm512_mul_ps(_mm512_loadu_ps(src + c), vinv));
    vsum = _mm512_add_epi32(vsum, q);
    _mm_storeu_si128(reinterpret_cast<__m128i*>(dst + c),
                     _mm512_maskz_cvtepi32_epi8(0xffff, _mm512_add_epi32(q, offset)));
  }
  alignas(64) int32_t lanes[16];
  _mm512_store_si512(lanes, vsum);
  for (int32_t l : lanes) sum += l;
#endif
  for (; c < dim; ++c) {
    const int v = cvRound(src[c] * inv);
    sum += v;
    dst[c] = static_cast<uint8_t>(as_unsigned ? v + 128 : v);
  }
  return sum;
}

inline QuantizedMap quantize(const FeatureMap& f, bool as_unsigned, cv::Rect region,
                             NonFinite non_finite = NonFinite::kThrow) {
  region &= cv::Rect(0, 0, f.width, f.height);
  QuantizedMap q;
  q.x0 = region.x;
  q.y0 = region.y;
  q.width = region.width;
  q.height = region.height;
  q.stride = (f.dim + 63) / 64 * 64;
  q.unsigned_offset = as_unsigned;
  const size_t n = static_cast<size_t>(q.width) * q.height;
  if (n == 0) return q;
  std::vector<float> row_max(static_cast<size_t>(q.height), 0.f);
  std::vector<uint8_t> row_bad(static_cast<size_t>(q.height), 0);
  cv::parallel_for_(cv::Range(0, q.height), [&](const cv::Range& rows) {
    for (int r = rows.start; r < rows.end; ++r) {
      const float* src = f.at(q.x0, q.y0 + r);
      bool bad = false;
      row_max[r] = finiteAbsMax(src, static_cast<size_t>(q.width) * f.dim, &bad);
      row_bad[r] = bad;
    }
  });
  const bool any_bad = std::find(row_bad.begin(), row_bad.end(), 1) != row_bad.end();
  if (any_bad && non_finite == NonFinite::kThrow) {
    throw Error("feature map contains NaN or infinite values");
  }
  if (any_bad) q.invalid.assign(n, 0);
  const float max_abs = *std::max_element(row_max.begin(), row_max.end());
  q.scale = max_abs > 0.f ? max_abs / 127.f : 1.f;
  const float inv = 1.f / q.scale;
  // Padding: 128 (the offset zero) in the unsigned map, 0 in the signed one: it adds nothing.
  q.data.assign(n * q.stride, as_unsigned ? 128 : 0);
  if (!as_unsigned) q.offset_sum.assign(n, 0);
  cv::parallel_for_(cv::Range(0, q.height), [&](const cv::Range& rows) {
    for (int r = rows.start; r < rows.end; ++r) {
      for (int x = 0; x < q.width; ++x) {
        const size_t p = static_cast<size_t>(r) * q.width + x;
        const float* src = f.at(q.x0 + x, q.y0 + r);
        uint8_t* dst = q.data.data() + p * q.stride;
        // The first pass found every non-finite value; only then is a pixel checked again.
        if (any_bad && !std::all_of(src, src + f.dim, [](float v) { return std::isfinite(v); })) {
          q.invalid[p] = 1;  // zeros (the padding value) stay in place
          continue;
        }
        const int32_t sum = quantizeVector(src, f.dim, inv, as_unsigned, dst);
        if (!as_unsigned) q.offset_sum[p] = 128 * sum;
      }
    }
  });
  return q;
}

inline QuantizedMap quantize(const FeatureMap& f, bool as_unsigned) {
  return quantize(f, as_unsigned, cv::Rect(0, 0, f.width, f.height));
}

// sum_c a[c] * b[c] with a as u8 and b as s8, over `stride` bytes (a multiple of 64).
inline int32_t dotU8S8(const uint8_t* a, const uint8_t* b, int stride) {
#ifdef SF_MATCH_VNNI
  __m512i acc = _mm512_setzero_si512();
  for (int i = 0; i < stride; i += 64) {
    acc = _mm512_dpbusd_epi32(acc, _mm512_loadu_si512(a + i), _mm512_loadu_si512(b + i));
  }
  alignas(64) int32_t lanes[16];
  _mm512_store_si512(lanes, acc);
  int32_t sum = 0;
  for (int32_t v : lanes) sum += v;
  return sum;
#else
  int32_t sum = 0;
  for (int i = 0; i < stride; ++i) sum += static_cast<int32_t>(a[i]) * static_cast<int8_t>(b[i]);
  return sum;
#endif
}

// Four independent dot products (a[j], b[j]); the four accumulators are reduced together, which
// amortises the horizontal sums that dominate a single short dot product.
inline void dotU8S8x4(const uint8_t* const a[4], const uint8_t* const b[4], int stride,
                      int32_t out[4]) {
#ifdef SF_MATCH_VNNI
  __m512i s0 = _mm512_setzero_si512(), s1 = s0, s2 = s0, s3 = s0;
  for (int i = 0; i < stride; i += 64) {
    s0 = _mm512_dpbusd_epi32(s0, _mm512_loadu_si512(a[0] + i), _mm512_loadu_si512(b[0] + i));
    s1 = _mm512_dpbusd_epi32(s1, _mm512_loadu_si512(a[1] + i), _mm512_loadu_si512(b[1] + i));
    s2 = _mm512_dpbusd_epi32(s2, _mm512_loadu_si512(a[2] + i), _mm512_loadu_si512(b[2] + i));
    s3 = _mm512_dpbusd_epi32(s3, _mm512_loadu_si512(a[3] + i), _mm512_loadu_si512(b[3] + i));
  }
  // The masked forms with an explicit zero source: GCC 12's unmasked ones pass an "undefined"
  // operand that trips -Wmaybe-uninitialized.
  const __m512i z = _mm512_setzero_si512();
  const __mmask16 all = 0xffff;
  // Per 128-bit block: [s0 s1 s0 s1] partial sums, then [s0 s1 s2 s3].
  const __m512i t01 = _mm512_add_epi32(_mm512_mask_unpacklo_epi32(z, all, s0, s1),
                                       _mm512_mask_unpackhi_epi32(z, all, s0, s1));
  const __m512i t23 = _mm512_add_epi32(_mm512_mask_unpacklo_epi32(z, all, s2, s3),
                                       _mm512_mask_unpackhi_epi32(z, all, s2, s3));
  const __m512i u = _mm512_add_epi32(_mm512_mask_unpacklo_epi64(z, 0xff, t01, t23),
                                     _mm512_mask_unpackhi_epi64(z, 0xff, t01, t23));
  const __m128i z4 = _mm_setzero_si128();
  __m128i r = _mm_add_epi32(_mm512_mask_extracti32x4_epi32(z4, 0xf, u, 0),
                            _mm512_mask_extracti32x4_epi32(z4, 0xf, u, 1));
  r = _mm_add_epi32(r, _mm512_mask_extracti32x4_epi32(z4, 0xf, u, 2));
  r = _mm_add_epi32(r, _mm512_mask_extracti32x4_epi32(z4, 0xf, u, 3));
  _mm_storeu_si128(reinterpret_cast<__m128i*>(out), r);
#else
  for (int j = 0; j < 4; ++j) out[j] = dotU8S8(a[j], b[j], stride);
#endif
}

}  // namespace detail
}  // namespace semantic_flow
