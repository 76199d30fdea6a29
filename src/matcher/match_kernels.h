#pragma once
// Internal helpers of the matcher's search code (not installed): a per-pixel best-first candidate
// list, label sets and a stateless hash; the int8 maps and their dot products are in
// matcher/quantized_features.h (shared with the SGM cost volumes). Kept inline so the inner loops
// see through them.
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/core/utility.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/feature_map.h"
#include "semantic_flow/matcher/quantized_features.h"
#include "semantic_flow/matcher/topk_matches.h"

namespace semantic_flow {
namespace detail {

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

// The value of rank k (0 = the largest) of a[0, m), 0 <= k < m; a is scratch (reordered).
// Quickselect whose partition step is AVX-512 compress stores (16 floats per instruction, no
// branch per element): std::nth_element's mispredicted compares on these short arrays
// (100-400 candidates) were the search's and the aggregation's largest single cost. Without
// AVX-512, std::nth_element. Values must not be NaN.
inline float valueOfRank(float* a, int m, int k) {
#if defined(__AVX512F__)
  constexpr int kSmall = 16;  // one register: ranks by counting
  thread_local std::vector<float> buffers;
  if (buffers.size() < 2 * (static_cast<size_t>(m) + 16)) buffers.resize(2 * (m + 16));
  float* out[2] = {buffers.data(), buffers.data() + m + 16};
  int side = 0;  // which output buffer the next partition writes (never the one being read)
  while (m > kSmall) {
    // Median of three as the pivot.
    float p0 = a[0], p1 = a[m / 2], p2 = a[m - 1];
    if (p0 < p1) std::swap(p0, p1);
    if (p1 < p2) std::swap(p1, p2);
    if (p0 < p1) std::swap(p0, p1);
    const __m512 pivot = _mm512_set1_ps(p1);
    float* greater = out[side];
    float* less = a == out[side ^ 1] ? a : out[side ^ 1];  // written behind the reads: safe
    int ng = 0, nl = 0;
    for (int i = 0; i < m; i += 16) {
      const __mmask16 valid =
          m - i >= 16 ? __mmask16(0xFFFF) : static_cast<__mmask16>((1u << (m - i)) - 1);
      const __m512 v = _mm512_maskz_loadu_ps(valid, a + i);
      const __mmask16 gt = _mm512_mask_cmp_ps_mask(valid, v, pivot, _CMP_GT_OQ);
      const __mmask16 lt = _mm512_mask_cmp_ps_mask(valid, v, pivot, _CMP_LT_OQ);
      _mm512_mask_compressstoreu_ps(greater + ng, gt, v);
      _mm512_mask_compressstoreu_ps(less + nl, lt, v);
      ng += __builtin_popcount(gt);
      nl += __builtin_popcount(lt);
    }
    const int ne = m - ng - nl;
    if (k < ng) {
      a = greater;
      m = ng;
    } else if (k < ng + ne) {
      return p1;
    } else {
      k -= ng + ne;
      a = less;
      m = nl;
    }
    side = a == out[0] ? 1 : 0;
  }
  // At most 16 left, one register: a[j] has the ranks [#greater, #greater-or-equal).
  const __mmask16 valid = static_cast<__mmask16>((1u << m) - 1);
  const __m512 v = _mm512_maskz_loadu_ps(valid, a);
  for (int j = 0; j < m; ++j) {
    const __m512 b = _mm512_set1_ps(a[j]);
    if (__builtin_popcount(_mm512_mask_cmp_ps_mask(valid, v, b, _CMP_GT_OQ)) > k) continue;
    if (__builtin_popcount(_mm512_mask_cmp_ps_mask(valid, v, b, _CMP_GE_OQ)) > k) return a[j];
  }
#endif
  std::nth_element(a, a + k, a + m, std::greater<float>());
  return a[k];
}

// Moves the best n of c[0, size) to its front. sorted: fully ordered best first; otherwise
// only the best is at [0] and the n-th best at [n - 1] (all a search's intermediate steps need:
// sorting 30 entries per pixel costs more than the rest of an aggregation step).
// The n-th best score is found on the bare floats first (a branch-free comparison on half the
// bytes; the tie-broken pair order was the search's largest single cost), then the candidates
// above it are collected and ties at it are resolved by label. c[n, size) is left unspecified.
inline void selectBest(Candidate* c, int size, int n, bool sorted) {
  if (n <= 0) return;
  if (n < size) {
    thread_local std::vector<float> scores;
    scores.resize(static_cast<size_t>(size));
    for (int i = 0; i < size; ++i) scores[i] = c[i].score;
    const float t = valueOfRank(scores.data(), size, n - 1);
    // The candidates at or above t, collected branch-free (the swaps' mispredicted branches
    // cost as much as the selection); more than n only when several share the score t.
    thread_local std::vector<Candidate> kept;
    kept.resize(static_cast<size_t>(size));
    Candidate* k = kept.data();
    int m = 0;
    for (int i = 0; i < size; ++i) {
      k[m] = c[i];
      m += c[i].score >= t;
    }
    if (m > n) {
      const int above = static_cast<int>(
          std::partition(k, k + m, [t](const Candidate& a) { return a.score > t; }) - k);
      // [above, m) hold score t; the smallest labels among them fill the remaining places.
      std::nth_element(k + above, k + (n - 1), k + m);
    }
    std::copy(k, k + n, c);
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
