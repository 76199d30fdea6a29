#pragma once
// Internal helpers of the matcher's search code (not installed): int8 feature maps and their dot
// products, and a per-pixel best-first candidate list. Kept inline so the inner loops see
// through them.
//
// Why int8: a 128-d fp32 dot product is bound by its 16 zmm loads (the query and the candidate),
// not by the 8 FMAs, and a 1242x375x128 fp32 map is 238 MB, far outside the caches. Quantised to
// int8 with one scale per map, a candidate is 2 zmm loads and 2 vpdpbusd (AVX-512 VNNI), the
// map is 60 MB, and the scores are exact integers, so every search ranks them identically.
// The error of the score is below one quantisation step per element (<1 % of max |f|).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#if defined(__AVX512F__) && defined(__AVX512VNNI__) && defined(__AVX512BW__)
#include <immintrin.h>
#define SF_MATCH_VNNI 1
#endif

#include <opencv2/core.hpp>
#include <opencv2/core/utility.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/feature_map.h"
#include "semantic_flow/matcher/topk_matches.h"

namespace semantic_flow {
namespace detail {

// A FeatureMap quantised to q = round(f / scale) in [-127, 127], each vector zero-padded to
// `stride` (a multiple of 64 bytes). The first image's vectors are stored offset to unsigned
// (q + 128, the u8 operand of vpdpbusd); the second image's stay signed and carry
// `offset_sum` = 128 * sum(q), which removes the offset again:
//   sum (q_a + 128) q_b - 128 sum q_b = sum q_a q_b.
struct QuantizedMap {
  int width = 0;
  int height = 0;
  int stride = 0;
  float scale = 1.f;
  bool unsigned_offset = false;  // true for the first image
  std::vector<uint8_t> data;     // u8 (first) or s8 bit patterns (second)
  std::vector<int32_t> offset_sum;

  const uint8_t* at(int x, int y) const {
    return data.data() + (static_cast<size_t>(y) * width + x) * stride;
  }
  int32_t offsetSum(int x, int y) const { return offset_sum[static_cast<size_t>(y) * width + x]; }
};

inline QuantizedMap quantize(const FeatureMap& f, bool as_first) {
  QuantizedMap q;
  q.width = f.width;
  q.height = f.height;
  q.stride = (f.dim + 63) / 64 * 64;
  q.unsigned_offset = as_first;
  float max_abs = 0.f;
  for (float v : f.data) {
    if (!std::isfinite(v)) throw Error("matcher: feature map contains NaN or infinite values");
    max_abs = std::max(max_abs, std::fabs(v));
  }
  q.scale = max_abs > 0.f ? max_abs / 127.f : 1.f;
  const float inv = 1.f / q.scale;
  const size_t n = static_cast<size_t>(f.width) * f.height;
  // Padding: 128 (the offset zero) in the first map, 0 in the second, so it adds nothing.
  q.data.assign(n * q.stride, as_first ? 128 : 0);
  if (!as_first) q.offset_sum.assign(n, 0);
  cv::parallel_for_(cv::Range(0, f.height), [&](const cv::Range& rows) {
    for (size_t p = static_cast<size_t>(rows.start) * f.width;
         p < static_cast<size_t>(rows.end) * f.width; ++p) {
      const float* src = f.data.data() + p * f.dim;
      uint8_t* dst = q.data.data() + p * q.stride;
      int32_t sum = 0;
      for (int c = 0; c < f.dim; ++c) {
        const int v = cvRound(src[c] * inv);  // |v| <= 127 by the choice of scale
        sum += v;
        dst[c] = static_cast<uint8_t>(as_first ? v + 128 : v);
      }
      if (!as_first) q.offset_sum[p] = 128 * sum;
    }
  });
  return q;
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

// Strict order of candidates: higher score first, ties broken by the smaller label so that every
// search (exhaustive, fast, aggregated) ranks equal scores identically.
inline bool better(float score_a, int32_t label_a, float score_b, int32_t label_b) {
  return score_a > score_b || (score_a == score_b && label_a < label_b);
}

struct Candidate {
  float score;
  int32_t label;
};

inline bool operator<(const Candidate& a, const Candidate& b) {
  return better(a.score, a.label, b.score, b.label);
}

// Stores the first n candidates (already ordered best first) as pixel (x, y)'s top-K list.
inline void storeCandidates(TopKMatches& out, int x, int y, const Candidate* c, int n) {
  float* scores = out.scores(x, y);
  int32_t* labels = out.labels(x, y);
  for (int i = 0; i < n; ++i) {
    scores[i] = c[i].score;
    labels[i] = c[i].label;
  }
  out.setCount(x, y, n);
}

// Moves the best n of c[0, size) to its front. sorted: fully ordered best first; otherwise
// only the best is at [0] and the n-th best at [n - 1] (all a search's intermediate steps need:
// sorting 30 entries per pixel costs more than the rest of an aggregation step).
// The n-th best score is found on the bare floats first (a branch-free comparison on half the
// bytes; the tie-broken pair order was the search's largest single cost), then the candidates
// above it are moved forward and ties at it are resolved by label.
inline void selectBest(Candidate* c, int size, int n, bool sorted) {
  if (n <= 0) return;
  if (n < size) {
    thread_local std::vector<float> scores;
    scores.resize(static_cast<size_t>(size));
    for (int i = 0; i < size; ++i) scores[i] = c[i].score;
    std::nth_element(scores.begin(), scores.begin() + (n - 1), scores.end(), std::greater<float>());
    const float t = scores[n - 1];
    int above = 0;
    for (int i = 0; i < size; ++i) {
      if (c[i].score > t) std::swap(c[above++], c[i]);
    }
    int tied = above;
    for (int i = above; i < size; ++i) {
      if (c[i].score == t) std::swap(c[tied++], c[i]);
    }
    // [above, tied) hold score t; the smallest labels among them fill the remaining places.
    if (tied > n) std::nth_element(c + above, c + (n - 1), c + tied);
  }
  if (sorted) {
    std::sort(c, c + n);
  } else if (n > 1) {
    std::iter_swap(c, std::min_element(c, c + n));                // the best to [0]
    std::iter_swap(c + (n - 1), std::max_element(c + 1, c + n));  // the n-th to [n - 1]
  }
}

// A best-first list of at most k candidates, kept sorted by insertion (k is ~30; most candidates
// of a search fail the first comparison with the current worst).
class BoundedList {
 public:
  BoundedList(float* scores, int32_t* labels, int k) : scores_(scores), labels_(labels), k_(k) {}
  int size() const { return n_; }
  void insert(float s, int32_t label) {
    if (n_ == k_ && !better(s, label, scores_[n_ - 1], labels_[n_ - 1])) return;
    int i = n_ < k_ ? n_++ : k_ - 1;
    while (i > 0 && better(s, label, scores_[i - 1], labels_[i - 1])) {
      scores_[i] = scores_[i - 1];
      labels_[i] = labels_[i - 1];
      --i;
    }
    scores_[i] = s;
    labels_[i] = label;
  }

 private:
  float* scores_;
  int32_t* labels_;
  int k_;
  int n_ = 0;
};

// A set of labels for one pixel at a time: open addressing in a power-of-two table small
// enough for L1 (a dense stamp per label of the 401x201 window is 320 KB, and the offers of a
// pixel hit it at random). Generation stamps, so nothing is cleared between pixels.
class LabelSet {
 public:
  // Room for `max_entries` labels per pixel at a load factor <= 1/2.
  explicit LabelSet(int max_entries) {
    int cap = 64;
    while (cap < 2 * max_entries) cap *= 2;
    mask_ = static_cast<uint32_t>(cap - 1);
    slots_.assign(static_cast<size_t>(cap), 0);
  }
  void clear() {
    if (++generation_ == 0) {  // wrapped: old stamps could collide
      std::fill(slots_.begin(), slots_.end(), 0);
      generation_ = 1;
    }
  }
  // True the first time `label` (>= 0) is inserted since clear().
  bool insert(int32_t label) {
    const uint64_t key = (static_cast<uint64_t>(generation_) << 32) | static_cast<uint32_t>(label);
    uint32_t h = (static_cast<uint32_t>(label) * 2654435761u) & mask_;
    while (true) {
      uint64_t& s = slots_[h];
      if (s == key) return false;
      if ((s >> 32) != generation_) {
        s = key;
        return true;
      }
      h = (h + 1) & mask_;
    }
  }

 private:
  std::vector<uint64_t> slots_;  // generation << 32 | label
  uint32_t mask_ = 0;
  uint32_t generation_ = 0;
};

// splitmix64: a stateless hash used as a per-pixel random source, so results do not depend on
// how cv::parallel_for_ splits the rows.
inline uint64_t mix64(uint64_t z) {
  z += 0x9e3779b97f4a7c15ull;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}

}  // namespace detail
}  // namespace semantic_flow
