#pragma once
// Internal helpers of the matcher's search code (not installed): a per-pixel best-first candidate
// list, label sets and a stateless hash; the int8 maps and their dot products are in
// matcher/quantized_features.h (shared with the SGM cost volumes). Kept inline so the inner loops
// see through them.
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
