#include "semantic_flow/matcher/cost_aggregation.h"

#include <algorithm>
#include <cmath>
#include <memory>
#include <string>

#include <opencv2/core/utility.hpp>

#include "match_kernels.h"
#include "semantic_flow/error.h"

namespace semantic_flow {

using detail::Candidate;

TopKMatches softmaxNormalise(const TopKMatches& matches, float temperature) {
  if (!(temperature > 0.f)) throw Error("softmaxNormalise: temperature must be > 0");
  TopKMatches out = matches;
  const float inv_t = 1.f / temperature;
  cv::parallel_for_(cv::Range(0, out.height()), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      for (int x = 0; x < out.width(); ++x) {
        const int n = out.count(x, y);
        if (n == 0) continue;
        float* s = out.scores(x, y);
        const float top = s[0];  // sorted best first: subtracting the max keeps exp() finite
        double sum = 0;
        for (int i = 0; i < n; ++i) {
          s[i] = std::exp((s[i] - top) * inv_t);
          sum += s[i];
        }
        const float inv = static_cast<float>(1.0 / sum);
        for (int i = 0; i < n; ++i) s[i] *= inv;
      }
    }
  });
  return out;
}

namespace {

// Sparse sums of one row after the horizontal pass: for every pixel the union of its row
// neighbours' labels with the summed excess values, the summed fill values and the number of
// contributing neighbours. Entries are written by index and the buffer only grows (once per
// pixel at most a window's worth is checked): push_back's capacity checks were a fifth of the
// aggregation time.
struct SparseRow {
  std::vector<int32_t> offsets;  // width + 1
  std::vector<Candidate> entries;
  std::vector<float> fill_sum;
  std::vector<int> contributors;

  explicit SparseRow(int width) : offsets(width + 1, 0), fill_sum(width), contributors(width) {}
};

// Per-pixel sums over the union of labels: open addressing in a power-of-two table (a dense
// slot per label of the 401x201 window is 640 KB, hit at random), the union enumerated through
// `touched`. The table is sized for the unions that occur (60-140 labels per pass at 1242x375),
// not for the largest possible one (25 x K): 1024 slots of 8 bytes (label + 1 with 0 = empty,
// and the sum; reset() empties only the touched ones), doubled when a union fills half of it.
// Sized for the worst case with a generation stamp per slot it was 24 KB, most of L1; this one
// made the aggregation ~10 % faster (sf_match_bench, one 1242x375 pair) with the same results.
class Accumulator {
 public:
  Accumulator() { resize(10); }
  void reset() {
    for (int i = 0; i < n_; ++i) slots_[touched_[i]].key = 0;
    n_ = 0;
  }
  void add(int32_t label, float v) {
    const uint32_t key = static_cast<uint32_t>(label) + 1;
    uint32_t h = (key * 2654435761u) >> shift_;
    while (slots_[h].key != 0 && slots_[h].key != key) h = (h + 1) & mask_;
    Slot& s = slots_[h];
    if (s.key == 0) {
      s.key = key;
      s.sum = v;
      touched_[n_++] = h;
      if (2 * n_ > static_cast<int>(mask_)) grow();
    } else {
      s.sum += v;
    }
  }
  int size() const { return n_; }
  int32_t label(int i) const { return static_cast<int32_t>(slots_[touched_[i]].key) - 1; }
  float sum(int i) const { return slots_[touched_[i]].sum; }

 private:
  struct Slot {
    uint32_t key = 0;  // label + 1; 0 = empty
    float sum = 0.f;
  };
  void resize(int bits) {
    shift_ = 32 - bits;
    mask_ = (1u << bits) - 1;
    slots_.assign(size_t{1} << bits, Slot());
    touched_.assign(size_t{1} << bits, 0);
  }
  // Twice the slots, the current union re-inserted (its order kept).
  void grow() {
    std::vector<Slot> old;
    old.reserve(static_cast<size_t>(n_));
    for (int i = 0; i < n_; ++i) old.push_back(slots_[touched_[i]]);
    resize(33 - shift_);
    n_ = 0;
    for (const Slot& s : old) add(static_cast<int32_t>(s.key) - 1, s.sum);
  }

  std::vector<Slot> slots_;
  std::vector<uint32_t> touched_;
  uint32_t mask_ = 0;
  int shift_ = 22;
  int n_ = 0;
};

// The per-thread working memory of aggregateOnce, kept between calls: allocating and zeroing it
// per stripe and iteration cost more than the sums.
struct Scratch {
  Accumulator acc;
  std::vector<Candidate> buffer;
  std::vector<SparseRow> ring;
  int width, side, ring_rows, per_neighbour;

  Scratch(int width_, int side_, int ring_rows_, int per_neighbour_)
      : buffer(static_cast<size_t>(side_) * side_ * per_neighbour_),
        ring(ring_rows_, SparseRow(width_)),
        width(width_),
        side(side_),
        ring_rows(ring_rows_),
        per_neighbour(per_neighbour_) {}
  static Scratch& forThread(int width, int side, int ring_rows, int per_neighbour) {
    thread_local std::unique_ptr<Scratch> s;
    if (!s || s->width != width || s->side != side || s->ring_rows != ring_rows ||
        s->per_neighbour != per_neighbour) {
      s = std::make_unique<Scratch>(width, side, ring_rows, per_neighbour);
    }
    return *s;
  }
};

// Moves the best n of c[0, size) to its front with the best m of them in [0, m) (m <= n), the
// best at [0] and the n-th at [n - 1] (sorted: fully ordered). The next iteration reads the first
// m as a neighbour's union_top labels and [n - 1] as its fill value.
void selectBestPrefix(Candidate* c, int size, int n, int m, bool sorted) {
  detail::selectBest(c, size, n, sorted);
  if (sorted || m >= n - 1) return;
  std::nth_element(c, c + (m - 1), c + (n - 1));  // [n - 1] stays the n-th
  if (m > 1) std::iter_swap(c, std::min_element(c, c + m));
}

// One iteration: `values` holds v_j(s) = c_j(s) - f_j per stored candidate, `fill` f_j. Each
// neighbour contributes its first `per_neighbour` entries (its best ones).
void aggregateOnce(const TopKMatches& in, const std::vector<float>& values,
                   const std::vector<float>& fill, int radius, int stride, int per_neighbour,
                   bool sorted, TopKMatches& out) {
  const int w = in.width();
  const int h = in.height();
  const int k = in.k();
  const SearchWindow& win = in.window();
  const int side = 2 * radius + 1;
  const int reach = radius * stride;  // farthest neighbour, in pixels
  const int ring_rows = 2 * reach + 1;
  const auto idx = [w](int x, int y) { return static_cast<size_t>(y) * w + x; };

  cv::parallel_for_(
      cv::Range(0, h),
      [&](const cv::Range& rows) {
        Scratch& scratch = Scratch::forThread(w, side, ring_rows, per_neighbour);
        Accumulator& acc = scratch.acc;
        std::vector<Candidate>& buffer = scratch.buffer;
        std::vector<SparseRow>& ring = scratch.ring;
        int next_row = std::max(0, rows.start - reach);  // next row the horizontal pass makes

        const auto horizontal = [&](int y, SparseRow& r) {
          int e = 0;
          for (int x = 0; x < w; ++x) {
            if (r.entries.size() < static_cast<size_t>(e + side * per_neighbour)) {
              r.entries.resize(std::max(2 * r.entries.size(), size_t(e + side * per_neighbour)));
            }
            acc.reset();
            float fill_sum = 0.f;
            int contributors = 0;
            for (int a = -radius; a <= radius; ++a) {
              const int xn = x + a * stride;
              if (xn < 0 || xn >= w) continue;
              const int n = std::min(per_neighbour, in.count(xn, y));
              if (n == 0) continue;
              fill_sum += fill[idx(xn, y)];
              ++contributors;
              const int32_t* l = in.labels(xn, y);
              const float* v = values.data() + idx(xn, y) * k;
              for (int i = 0; i < n; ++i) acc.add(l[i], v[i]);
            }
            r.fill_sum[x] = fill_sum;
            r.contributors[x] = contributors;
            Candidate* dst = r.entries.data() + e;
            for (int i = 0; i < acc.size(); ++i) dst[i] = {acc.sum(i), acc.label(i)};
            e += acc.size();
            r.offsets[x + 1] = e;
          }
        };

        for (int y = rows.start; y < rows.end; ++y) {
          const int y_hi = std::min(h - 1, y + reach);
          for (; next_row <= y_hi; ++next_row) horizontal(next_row, ring[next_row % ring_rows]);
          for (int x = 0; x < w; ++x) {
            if (in.count(x, y) == 0) {  // not queried: stays without candidates
              // (Clearing only when needed: a strided query leaves most pixels empty, and
              // rewriting their K slots every iteration was most of its aggregation time.)
              if (out.count(x, y) != 0) out.setCount(x, y, 0);
              continue;
            }
            acc.reset();
            float fill_sum = 0.f;
            int contributors = 0;
            for (int b = -radius; b <= radius; ++b) {
              const int yn = y + b * stride;
              if (yn < 0 || yn >= h) continue;
              const SparseRow& r = ring[yn % ring_rows];
              fill_sum += r.fill_sum[x];
              contributors += r.contributors[x];
              const Candidate* c = r.entries.data();
              for (int e = r.offsets[x]; e < r.offsets[x + 1]; ++e) acc.add(c[e].label, c[e].score);
            }
            const float inv_n = 1.f / contributors;  // >= 1: the pixel itself
            int size = 0;
            for (int i = 0; i < acc.size(); ++i) {
              const int32_t l = acc.label(i);
              const int x2 = x + win.dx(l);
              const int y2 = y + win.dy(l);
              if (x2 < 0 || y2 < 0 || x2 >= w || y2 >= h) continue;
              buffer[size++] = {(fill_sum + acc.sum(i)) * inv_n, l};
            }
            const int n = std::min(k, size);
            selectBestPrefix(buffer.data(), size, n, std::min(n, per_neighbour), sorted);
            detail::storeCandidates(out, x, y, buffer.data(), n);
          }
        }
      },
      std::min<double>(h, 4.0 * cv::getNumThreads() + 4.0));
}

}  // namespace

TopKMatches aggregateCosts(const TopKMatches& matches, const AggregationOptions& options) {
  if (matches.empty()) throw Error("aggregateCosts: empty matches");
  if (options.window < 1 || options.window % 2 == 0) {
    throw Error("aggregateCosts: window must be odd and >= 1, got " +
                std::to_string(options.window));
  }
  if (options.iterations < 0) throw Error("aggregateCosts: negative iteration count");
  if (options.union_top < 0 || options.stride < 1) {
    throw Error("aggregateCosts: union_top must be >= 0 and stride >= 1");
  }
  const bool softmax = options.mode == AggregationMode::kSoftmax;
  TopKMatches current =
      softmax ? softmaxNormalise(matches, options.temperature) : TopKMatches(matches);
  const int w = current.width();
  const int h = current.height();
  const int k = current.k();
  std::vector<float> values(static_cast<size_t>(w) * h * k, 0.f);
  std::vector<float> fill(static_cast<size_t>(w) * h, 0.f);
  TopKMatches next(w, h, k, current.window());
  const int per_neighbour = options.union_top > 0 ? std::min(options.union_top, k) : k;
  for (int t = 0; t < options.iterations; ++t) {
    cv::parallel_for_(cv::Range(0, h), [&](const cv::Range& rows) {
      for (int y = rows.start; y < rows.end; ++y) {
        for (int x = 0; x < w; ++x) {
          const int n = current.count(x, y);
          if (n == 0) continue;
          const size_t i = static_cast<size_t>(y) * w + x;
          const float* s = current.scores(x, y);
          const float f = softmax ? 0.f : s[n - 1];
          fill[i] = f;
          for (int j = 0; j < n; ++j) values[i * k + j] = s[j] - f;
        }
      }
    });
    aggregateOnce(current, values, fill, options.window / 2, options.stride, per_neighbour,
                  t == options.iterations - 1, next);
    std::swap(current, next);
  }
  return current;
}

}  // namespace semantic_flow
