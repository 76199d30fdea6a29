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
// contributing neighbours. Sized once for the worst case (every neighbour's labels distinct) and
// filled by index: push_back's capacity checks were a fifth of the aggregation time.
struct SparseRow {
  std::vector<int32_t> offsets;  // width + 1
  std::vector<Candidate> entries;
  std::vector<float> fill_sum;
  std::vector<int> contributors;

  SparseRow(int width, int max_entries)
      : offsets(width + 1, 0), entries(max_entries), fill_sum(width), contributors(width) {}
};

// Dense per-label accumulator with a stamp, so that nothing is cleared between pixels and a
// pixel's union is enumerated through `touched` only.
class Accumulator {
 public:
  Accumulator(int labels, int max_union)
      : slots_(static_cast<size_t>(labels)), touched_(static_cast<size_t>(max_union)) {}
  void reset() {
    if (++current_ == 0) {
      for (auto& s : slots_) s.stamp = 0;
      current_ = 1;
    }
    n_ = 0;
  }
  void add(int32_t label, float v) {
    Slot& s = slots_[label];
    if (s.stamp != current_) {
      s.stamp = current_;
      s.sum = 0.f;
      touched_[n_++] = label;
    }
    s.sum += v;
  }
  int size() const { return n_; }
  int32_t touched(int i) const { return touched_[i]; }
  float sum(int32_t label) const { return slots_[label].sum; }

 private:
  struct Slot {
    uint32_t stamp = 0;
    float sum = 0.f;
  };
  std::vector<Slot> slots_;
  std::vector<int32_t> touched_;
  int n_ = 0;
  uint32_t current_ = 0;
};

// The per-thread working memory of aggregateOnce (several MB for a KITTI row band), kept between
// calls: allocating and zeroing it per stripe and iteration cost more than the sums.
struct Scratch {
  Accumulator acc;
  std::vector<Candidate> buffer;
  std::vector<SparseRow> ring;
  int labels, width, side, k;

  Scratch(int labels_, int width_, int side_, int k_)
      : acc(labels_, side_ * side_ * k_),
        buffer(static_cast<size_t>(side_) * side_ * k_),
        ring(side_, SparseRow(width_, width_ * side_ * k_)),
        labels(labels_),
        width(width_),
        side(side_),
        k(k_) {}
  static Scratch& forThread(int labels, int width, int side, int k) {
    thread_local std::unique_ptr<Scratch> s;
    if (!s || s->labels != labels || s->width != width || s->side != side || s->k != k) {
      s = std::make_unique<Scratch>(labels, width, side, k);
    }
    return *s;
  }
};

// One iteration: `values` holds v_j(s) = c_j(s) - f_j per stored candidate, `fill` f_j.
// sorted: see detail::selectBest (only the last iteration needs fully sorted lists).
void aggregateOnce(const TopKMatches& in, const std::vector<float>& values,
                   const std::vector<float>& fill, int radius, bool sorted, TopKMatches& out) {
  const int w = in.width();
  const int h = in.height();
  const int k = in.k();
  const SearchWindow& win = in.window();
  const int side = 2 * radius + 1;
  const auto idx = [w](int x, int y) { return static_cast<size_t>(y) * w + x; };

  cv::parallel_for_(
      cv::Range(0, h),
      [&](const cv::Range& rows) {
        Scratch& scratch = Scratch::forThread(win.numLabels(), w, side, k);
        Accumulator& acc = scratch.acc;
        std::vector<Candidate>& buffer = scratch.buffer;
        std::vector<SparseRow>& ring = scratch.ring;
        int next_row = std::max(0, rows.start - radius);  // next row the horizontal pass makes

        const auto horizontal = [&](int y, SparseRow& r) {
          int e = 0;
          for (int x = 0; x < w; ++x) {
            acc.reset();
            float fill_sum = 0.f;
            int contributors = 0;
            for (int xn = std::max(0, x - radius); xn <= std::min(w - 1, x + radius); ++xn) {
              const int n = in.count(xn, y);
              if (n == 0) continue;
              fill_sum += fill[idx(xn, y)];
              ++contributors;
              const int32_t* l = in.labels(xn, y);
              const float* v = values.data() + idx(xn, y) * k;
              for (int i = 0; i < n; ++i) acc.add(l[i], v[i]);
            }
            r.fill_sum[x] = fill_sum;
            r.contributors[x] = contributors;
            for (int i = 0; i < acc.size(); ++i) {
              const int32_t l = acc.touched(i);
              r.entries[e++] = {acc.sum(l), l};
            }
            r.offsets[x + 1] = e;
          }
        };

        for (int y = rows.start; y < rows.end; ++y) {
          const int y_lo = std::max(0, y - radius);
          const int y_hi = std::min(h - 1, y + radius);
          for (; next_row <= y_hi; ++next_row) horizontal(next_row, ring[next_row % side]);
          for (int x = 0; x < w; ++x) {
            acc.reset();
            float fill_sum = 0.f;
            int contributors = 0;
            for (int yn = y_lo; yn <= y_hi; ++yn) {
              const SparseRow& r = ring[yn % side];
              fill_sum += r.fill_sum[x];
              contributors += r.contributors[x];
              const Candidate* c = r.entries.data();
              for (int e = r.offsets[x]; e < r.offsets[x + 1]; ++e) acc.add(c[e].label, c[e].score);
            }
            if (contributors == 0) {
              out.setCount(x, y, 0);
              continue;
            }
            const float inv_n = 1.f / contributors;
            int size = 0;
            for (int i = 0; i < acc.size(); ++i) {
              const int32_t l = acc.touched(i);
              const int x2 = x + win.dx(l);
              const int y2 = y + win.dy(l);
              if (x2 < 0 || y2 < 0 || x2 >= w || y2 >= h) continue;
              buffer[size++] = {(fill_sum + acc.sum(l)) * inv_n, l};
            }
            const int n = std::min(k, size);
            detail::selectBest(buffer.data(), size, n, sorted);
            float* s = out.scores(x, y);
            int32_t* lb = out.labels(x, y);
            for (int i = 0; i < n; ++i) {
              s[i] = buffer[i].score;
              lb[i] = buffer[i].label;
            }
            out.setCount(x, y, n);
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
  const bool softmax = options.mode == AggregationMode::kSoftmax;
  TopKMatches current =
      softmax ? softmaxNormalise(matches, options.temperature) : TopKMatches(matches);
  const int w = current.width();
  const int h = current.height();
  const int k = current.k();
  std::vector<float> values(static_cast<size_t>(w) * h * k, 0.f);
  std::vector<float> fill(static_cast<size_t>(w) * h, 0.f);
  TopKMatches next(w, h, k, current.window());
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
    aggregateOnce(current, values, fill, options.window / 2, t == options.iterations - 1, next);
    std::swap(current, next);
  }
  return current;
}

}  // namespace semantic_flow
