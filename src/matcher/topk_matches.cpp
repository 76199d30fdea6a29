#include "semantic_flow/matcher/topk_matches.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <string>

#include <opencv2/core/utility.hpp>

#include "match_kernels.h"
#include "semantic_flow/error.h"

namespace semantic_flow {

using detail::BoundedList;
using detail::Candidate;

SearchWindow SearchWindow::forImageWidth(int width) {
  if (width <= 0) throw Error("SearchWindow::forImageWidth: width must be positive");
  // KITTI: 1242 px wide, window 400x200 (half sizes 200, 100).
  const double scale = width / 1242.0;
  return SearchWindow(std::max(1, static_cast<int>(std::lround(200.0 * scale))),
                      std::max(1, static_cast<int>(std::lround(100.0 * scale))));
}

TopKMatches::TopKMatches(int width, int height, int k, const SearchWindow& window)
    : width_(width), height_(height), k_(k), window_(window) {
  if (width < 0 || height < 0) throw Error("TopKMatches: negative size");
  if (k < 1 || k > std::numeric_limits<uint16_t>::max()) {
    throw Error("TopKMatches: k must be in [1, 65535], got " + std::to_string(k));
  }
  const size_t n = static_cast<size_t>(width) * height;
  labels_.assign(n * k, -1);
  scores_.assign(n * k, -std::numeric_limits<float>::infinity());
  counts_.assign(n, 0);
}

void TopKMatches::setCount(int x, int y, int n) {
  if (n < 0 || n > k_) throw Error("TopKMatches::setCount: count out of range");
  counts_[index(x, y)] = static_cast<uint16_t>(n);
  int32_t* l = labels(x, y);
  float* s = scores(x, y);
  for (int i = n; i < k_; ++i) {
    l[i] = -1;
    s[i] = -std::numeric_limits<float>::infinity();
  }
}

cv::Mat TopKMatches::bestFlow() const {
  cv::Mat flow(height_, width_, CV_32FC2);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  for (int y = 0; y < height_; ++y) {
    auto* row = flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < width_; ++x) {
      if (count(x, y) == 0) {
        row[x] = cv::Vec2f(nan, nan);
      } else {
        const int32_t l = labels(x, y)[0];
        row[x] = cv::Vec2f(static_cast<float>(window_.dx(l)), static_cast<float>(window_.dy(l)));
      }
    }
  }
  return flow;
}

cv::Mat TopKMatches::bestScore() const {
  cv::Mat score(height_, width_, CV_32F);
  for (int y = 0; y < height_; ++y) {
    auto* row = score.ptr<float>(y);
    for (int x = 0; x < width_; ++x) {
      row[x] = count(x, y) ? scores(x, y)[0] : std::numeric_limits<float>::quiet_NaN();
    }
  }
  return score;
}

namespace {

void checkPair(const FeatureMap& first, const FeatureMap& second, const char* who) {
  const std::string w(who);
  if (first.empty() || second.empty() || first.width <= 0 || first.height <= 0 || first.dim <= 0) {
    throw Error(w + ": empty feature map");
  }
  if (first.width != second.width || first.height != second.height || first.dim != second.dim) {
    throw Error(w + ": feature maps differ in size (" + std::to_string(first.width) + "x" +
                std::to_string(first.height) + "x" + std::to_string(first.dim) + " vs " +
                std::to_string(second.width) + "x" + std::to_string(second.height) + "x" +
                std::to_string(second.dim) + ")");
  }
  const size_t expected = static_cast<size_t>(first.width) * first.height * first.dim;
  if (first.data.size() != expected || second.data.size() != expected) {
    throw Error(w + ": feature map data size does not match width*height*dim");
  }
}

void checkWindowAndK(const SearchWindow& window, int k, const char* who) {
  const std::string w(who);
  if (window.rx < 0 || window.ry < 0) throw Error(w + ": negative search window");
  if (k < 1) throw Error(w + ": k must be >= 1");
  if (k > window.numLabels()) {
    throw Error(w + ": k = " + std::to_string(k) + " exceeds the " +
                std::to_string(window.numLabels()) + " labels of the search window");
  }
}

// Rows are split into more stripes than threads so that uneven rows (borders, textureless
// areas with many candidates) balance out.
double stripesFor(int rows) {
  return std::min<double>(rows, 4.0 * cv::getNumThreads() + 4.0);
}

// One pyramid level: both images quantised (match_kernels.h) and the window at this scale.
struct Level {
  detail::QuantizedMap first;
  detail::QuantizedMap second;
  SearchWindow window;
  float scale = 1.f;  // score = scale * (integer dot - offset sum of the candidate)

  Level(const FeatureMap& a, const FeatureMap& b, const SearchWindow& w)
      : first(detail::quantize(a, true)),
        second(detail::quantize(b, false)),
        window(w),
        scale(first.scale * second.scale) {}
  int width() const { return first.width; }
  int height() const { return first.height; }
  float score(int32_t dot, int x2, int y2) const {
    return scale * static_cast<float>(dot - second.offsetSum(x2, y2));
  }
};

// The pixels a search answers: per row, the sorted columns that are queried.
struct QuerySet {
  std::vector<std::vector<int>> columns;  // columns[y]
  bool all = true;                        // every pixel (columns left empty)

  bool queried(int x, int y) const {
    return all || std::binary_search(columns[y].begin(), columns[y].end(), x);
  }
};

QuerySet makeQuerySet(int w, int h, int stride, const cv::Mat& mask) {
  QuerySet q;
  if (stride == 1 && mask.empty()) return q;
  q.all = false;
  q.columns.resize(h);
  for (int y = 0; y < h; ++y) {
    const uint8_t* m = mask.empty() ? nullptr : mask.ptr<uint8_t>(y);
    const bool grid_row = y % stride == 0;
    for (int x = 0; x < w; ++x) {
      if ((grid_row && x % stride == 0) || (m && m[x])) q.columns[y].push_back(x);
    }
  }
  return q;
}

// Calls pixel(scratch, x, y) for every queried pixel of a w x h level, in parallel over bands of
// kBandRows rows and column by column inside a band; `scratch` is the per-stripe working memory
// that make_scratch() returns. Neighbouring pixels hold nearly the same labels, so pixel
// (x, y + 1) scores label (dx, dy - 1) where (x, y) scored (dx, dy): the same vector of image 2,
// which the band then reads from L1 once instead of from memory once per row (the refinement
// levels are bound by those loads: sf_match_bench at 1242x375, finest level 1.75 / 1.74 s row by
// row, 1.52 / 1.44 s in bands of 8). Every pixel's list is a function of the previous level
// only, so the order does not change any result.
constexpr int kBandRows = 8;

template <class MakeScratch, class Pixel>
void forEachPixelBanded(int w, int h, const QuerySet& query, MakeScratch make_scratch,
                        Pixel pixel) {
  const int bands = (h + kBandRows - 1) / kBandRows;
  cv::parallel_for_(
      cv::Range(0, bands),
      [&](const cv::Range& range) {
        auto scratch = make_scratch();
        for (int band = range.start; band < range.end; ++band) {
          const int y0 = kBandRows * band;
          const int y1 = std::min(y0 + kBandRows, h);
          if (query.all) {
            for (int x = 0; x < w; ++x) {
              for (int y = y0; y < y1; ++y) pixel(scratch, x, y);
            }
            continue;
          }
          // The band's queried columns, merged in column order.
          size_t next[kBandRows] = {};
          while (true) {
            int row = -1, col = 0;
            for (int y = y0; y < y1; ++y) {
              const std::vector<int>& c = query.columns[y];
              const size_t i = next[y - y0];
              if (i < c.size() && (row < 0 || c[i] < col)) {
                row = y;
                col = c[i];
              }
            }
            if (row < 0) break;
            ++next[row - y0];
            pixel(scratch, col, row);
          }
        }
      },
      stripesFor(bands));
}

// Exhaustive search of the roi pixels in [x0, x0 + len) of roi row `ry` into `out` (roi-sized).
// Queries are processed in tiles of consecutive pixels of one row: each second-image vector is
// loaded once per tile and scored against the tile's queries from L1 (cpu-budget.md: banding
// pays 2.4x), four dot products at a time.
void exhaustiveRun(const Level& lv, const cv::Rect& roi, int ry, int run_x0, int run_len,
                   std::vector<BoundedList>& lists, TopKMatches& out) {
  constexpr int kTile = 8;
  const int k = out.k();
  const SearchWindow& window = lv.window;
  const int stride = lv.first.stride;
  const int y = roi.y + ry;
  for (int tx = run_x0; tx < run_x0 + run_len; tx += kTile) {
    const int x0 = roi.x + tx;
    const int nq = std::min(kTile, run_x0 + run_len - tx);
    lists.clear();
    for (int q = 0; q < nq; ++q)
      lists.emplace_back(out.scores(tx + q, ry), out.labels(tx + q, ry), k);
    for (int dy = -window.ry; dy <= window.ry; ++dy) {
      const int y2 = y + dy;
      if (y2 < 0 || y2 >= lv.height()) continue;
      const int x2_lo = std::max(0, x0 - window.rx);
      const int x2_hi = std::min(lv.width() - 1, x0 + nq - 1 + window.rx);
      for (int x2 = x2_lo; x2 <= x2_hi; ++x2) {
        const uint8_t* b = lv.second.at(x2, y2);
        // Tile pixels q with |x2 - (x0 + q)| <= rx, in groups of four (a short group repeats its
        // last query; the extra results are dropped).
        const int q_lo = std::max(0, x2 - window.rx - x0);
        const int q_hi = std::min(nq - 1, x2 + window.rx - x0);
        for (int q = q_lo; q <= q_hi; q += 4) {
          const uint8_t* as[4];
          const uint8_t* bs[4] = {b, b, b, b};
          for (int j = 0; j < 4; ++j) as[j] = lv.first.at(x0 + std::min(q + j, q_hi), y);
          int32_t dots[4];
          detail::dotU8S8x4(as, bs, stride, dots);
          for (int j = 0; j < 4 && q + j <= q_hi; ++j) {
            lists[q + j].insert(lv.score(dots[j], x2, y2), window.label(x2 - x0 - q - j, dy));
          }
        }
      }
    }
    for (int q = 0; q < nq; ++q) out.setCount(tx + q, ry, lists[q].size());
  }
}

// Exhaustive search of `roi` (all its pixels, or those of `query` in image coordinates).
void exhaustiveInto(const Level& lv, const cv::Rect& roi, const QuerySet& query, TopKMatches& out) {
  cv::parallel_for_(
      cv::Range(0, roi.height),
      [&](const cv::Range& rows) {
        std::vector<BoundedList> lists;
        for (int ry = rows.start; ry < rows.end; ++ry) {
          if (query.all) {
            exhaustiveRun(lv, roi, ry, 0, roi.width, lists, out);
            continue;
          }
          // Runs of consecutive queried columns inside the roi.
          const std::vector<int>& cols = query.columns[roi.y + ry];
          size_t i = 0;
          while (i < cols.size()) {
            size_t j = i + 1;
            while (j < cols.size() && cols[j] == cols[j - 1] + 1) ++j;
            const int lo = std::max(cols[i], roi.x), hi = std::min(cols[j - 1] + 1, roi.br().x);
            if (lo < hi) exhaustiveRun(lv, roi, ry, lo - roi.x, hi - lo, lists, out);
            i = j;
          }
        }
      },
      stripesFor(roi.height));
}

// ---------------------------------------------------------------- fast search

// 2x2 average with ceil sizes: the coarse feature of a block is the mean of its fine features,
// so a coarse dot product is the mean correlation of the blocks (a smoothed matching score).
FeatureMap downsample(const FeatureMap& f) {
  FeatureMap out((f.width + 1) / 2, (f.height + 1) / 2, f.dim);
  cv::parallel_for_(cv::Range(0, out.height), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      for (int x = 0; x < out.width; ++x) {
        float* o = out.at(x, y);
        int n = 0;
        for (int yy = 2 * y; yy <= std::min(2 * y + 1, f.height - 1); ++yy) {
          for (int xx = 2 * x; xx <= std::min(2 * x + 1, f.width - 1); ++xx) {
            const float* in = f.at(xx, yy);
            for (int c = 0; c < f.dim; ++c) o[c] += in[c];
            ++n;
          }
        }
        const float inv = 1.f / n;
        for (int c = 0; c < f.dim; ++c) o[c] *= inv;
      }
    }
  });
  return out;
}

SearchWindow halve(const SearchWindow& w) {
  // Ceil so that the coarse window still covers the fine one after doubling.
  return SearchWindow((w.rx + 1) / 2, (w.ry + 1) / 2);
}

// Per-stripe scratch of the fast search: the labels seen for the current pixel (a small hash
// set, nothing is cleared between pixels), its scored candidates and the ones still to score.
// Both lists are fixed-size arrays written by index: push_back of a braced temporary made GCC
// store its fields separately and reload them as one wider word, a store-forwarding stall that
// was a sixth of the finest level's time.
class Scratch {
 public:
  // `max_offers`: a bound on the labels one pixel can be offered (its own included).
  explicit Scratch(int max_offers) : seen_(max_offers), scored_(max_offers), pending_(max_offers) {}
  void nextPixel() {
    seen_.clear();
    n_scored_ = 0;
    n_pending_ = 0;
  }
  // True the first time `label` is seen for the current pixel.
  bool visit(int32_t label) { return seen_.insert(label); }
  // A candidate whose score is already known (the pixel's own list); `label` must be visited.
  void addScored(float score, int32_t label) {
    Candidate& c = scored_[n_scored_++];
    c.score = score;
    c.label = label;
  }
  // Label (dx, dy) for pixel (x, y), queued if it is new for this pixel, inside the window and
  // lands inside the second image.
  void offer(const Level& lv, int x, int y, int dx, int dy) {
    if (!lv.window.contains(dx, dy)) return;
    const int x2 = x + dx;
    const int y2 = y + dy;
    if (x2 < 0 || y2 < 0 || x2 >= lv.width() || y2 >= lv.height()) return;
    const int32_t label = lv.window.label(dx, dy);
    if (visit(label)) {
      Pending& p = pending_[n_pending_++];
      p.label = label;
      p.x2 = x2;
      p.y2 = y2;
    }
  }
  // Scores the queued labels four at a time and appends them to the scored ones.
  void scorePending(const Level& lv, int x, int y) {
    const uint8_t* a = lv.first.at(x, y);
    const uint8_t* as[4] = {a, a, a, a};
    const int n = n_pending_;
    for (int i = 0; i < n; i += 4) {
      const uint8_t* bs[4];
      for (int j = 0; j < 4; ++j) {
        const Pending& p = pending_[std::min(i + j, n - 1)];
        bs[j] = lv.second.at(p.x2, p.y2);
      }
      int32_t dots[4];
      detail::dotU8S8x4(as, bs, lv.first.stride, dots);
      for (int j = 0; j < 4 && i + j < n; ++j) {
        const Pending& p = pending_[i + j];
        addScored(lv.score(dots[j], p.x2, p.y2), p.label);
      }
    }
    n_pending_ = 0;
  }
  // Scores what is queued and keeps the best k as pixel (x, y) of `out` (see selectBest for
  // `sorted`).
  void store(const Level& lv, int x, int y, TopKMatches& out, bool sorted) {
    scorePending(lv, x, y);
    const int n = std::min(out.k(), n_scored_);
    detail::selectBest(scored_.data(), n_scored_, n, sorted);
    detail::storeCandidates(out, x, y, scored_.data(), n);
  }

 private:
  struct Pending {
    int32_t label;
    int x2, y2;
  };
  detail::LabelSet seen_;
  std::vector<Candidate> scored_;
  std::vector<Pending> pending_;
  int n_scored_ = 0, n_pending_ = 0;
};

// Offers pixel (x, y) of `lv` the refinements 2D + {-radius..radius}^2 of the first n_max labels
// D of parent pixel (px, py).
void offerRefinedParent(Scratch& s, const Level& lv, const TopKMatches& parent, int x, int y,
                        int px, int py, int n_max, int radius) {
  const SearchWindow& pw = parent.window();
  const int n = std::min(n_max, parent.count(px, py));
  const int32_t* pl = parent.labels(px, py);
  for (int i = 0; i < n; ++i) {
    const int cx = 2 * pw.dx(pl[i]);
    const int cy = 2 * pw.dy(pl[i]);
    for (int ey = -radius; ey <= radius; ++ey) {
      for (int ex = -radius; ex <= radius; ++ex) s.offer(lv, x, y, cx + ex, cy + ey);
    }
  }
}

// Level l from the parent level l+1: each parent label D becomes 2D + {-r..r}^2.
TopKMatches refineFromParent(const Level& lv, const TopKMatches& parent, int k, int radius,
                             bool sorted) {
  TopKMatches out(lv.width(), lv.height(), k, lv.window);
  forEachPixelBanded(
      lv.width(), lv.height(), QuerySet(),
      [&] { return Scratch(parent.k() * (2 * radius + 1) * (2 * radius + 1)); },
      [&](Scratch& s, int x, int y) {
        const int py = std::min(y / 2, parent.height() - 1);
        const int px = std::min(x / 2, parent.width() - 1);
        s.nextPixel();
        offerRefinedParent(s, lv, parent, x, y, px, py, parent.k(), radius);
        s.store(lv, x, y, out, sorted);
      });
  return out;
}

// One Jacobi pass of PatchMatch propagation + random search: each pixel keeps its own candidates
// and scores the labels of its 4-neighbours it does not hold yet plus random labels around its
// best one (radius halving from the whole window). Jacobi (read `in`, write a copy) rather than
// the sequential raster order of PatchMatch so that rows can run in parallel; the coarse-to-fine
// initialisation leaves mostly local corrections, which a few passes deliver.
void propagate(const Level& lv, const TopKMatches& in, int samples, uint64_t seed, bool sorted,
               TopKMatches& out) {
  const int w = in.width();
  const int h = in.height();
  const SearchWindow& win = lv.window;
  forEachPixelBanded(
      w, h, QuerySet(), [&] { return Scratch(5 * in.k() + samples); },
      [&](Scratch& s, int x, int y) {
        s.nextPixel();
        const int n = in.count(x, y);
        const int32_t* own = in.labels(x, y);
        const float* own_s = in.scores(x, y);
        for (int i = 0; i < n; ++i) {
          s.visit(own[i]);
          s.addScored(own_s[i], own[i]);
        }
        const int nx[4] = {x - 1, x + 1, x, x};
        const int ny[4] = {y, y, y - 1, y + 1};
        for (int j = 0; j < 4; ++j) {
          if (nx[j] < 0 || ny[j] < 0 || nx[j] >= w || ny[j] >= h) continue;
          const int m = in.count(nx[j], ny[j]);
          const int32_t* nl = in.labels(nx[j], ny[j]);
          for (int i = 0; i < m; ++i) s.offer(lv, x, y, win.dx(nl[i]), win.dy(nl[i]));
        }
        if (n > 0 && samples > 0) {
          const int bx = win.dx(own[0]);
          const int by = win.dy(own[0]);
          uint64_t r = detail::mix64(seed ^ (static_cast<uint64_t>(y) * w + x));
          for (int i = 0; i < samples; ++i) {
            const int rx = std::max(1, win.rx >> i);
            const int ry = std::max(1, win.ry >> i);
            r = detail::mix64(r);
            const int dx = bx + static_cast<int>((r & 0xffffffffu) % (2u * rx + 1)) - rx;
            const int dy = by + static_cast<int>((r >> 32) % (2u * ry + 1)) - ry;
            s.offer(lv, x, y, dx, dy);
          }
        }
        s.store(lv, x, y, out, sorted);
      });
}

// The finest level from its parent, pixel by pixel (TopKSearchOptions::refine_parents): the
// best labels of the pixel's own parent and of the three other parents nearest to the pixel's
// centre (x even lies in the left half of its parent, so the left neighbour is nearer). The
// parent's lists must be sorted best first.
void refineFinest(const Level& lv, const TopKMatches& parent, const TopKSearchOptions& o,
                  const QuerySet& query, TopKMatches& out) {
  const int radius = o.refine_radius;
  const int own_n = o.refine_parents > 0 ? std::min(o.refine_parents, parent.k()) : parent.k();
  const int near_n = std::min(o.neighbour_parents, parent.k());
  const int side = 2 * radius + 1;
  const int pw_w = parent.width(), pw_h = parent.height();
  const auto nearer = [](int v, int p, int n) {
    return std::clamp(v % 2 == 0 ? p - 1 : p + 1, 0, n - 1);
  };
  const auto offerParent = [&](Scratch& s, int x, int y, int px, int py, int n_max) {
    offerRefinedParent(s, lv, parent, x, y, px, py, n_max, radius);
  };
  forEachPixelBanded(
      lv.width(), lv.height(), query, [&] { return Scratch((own_n + 3 * near_n) * side * side); },
      [&](Scratch& s, int x, int y) {
        const int px = std::min(x / 2, pw_w - 1), py = std::min(y / 2, pw_h - 1);
        s.nextPixel();
        offerParent(s, x, y, px, py, own_n);
        if (near_n > 0) {
          const int qx = nearer(x, px, pw_w), qy = nearer(y, py, pw_h);
          if (qx != px) offerParent(s, x, y, qx, py, near_n);
          if (qy != py) offerParent(s, x, y, px, qy, near_n);
          if (qx != px && qy != py) offerParent(s, x, y, qx, qy, near_n);
        }
        s.store(lv, x, y, out, true);
      });
}

}  // namespace

TopKMatches exhaustiveTopK(const FeatureMap& first, const FeatureMap& second,
                           const SearchWindow& window, int k, cv::Rect roi) {
  checkPair(first, second, "exhaustiveTopK");
  checkWindowAndK(window, k, "exhaustiveTopK");
  const cv::Rect image(0, 0, first.width, first.height);
  if (roi.empty()) roi = image;
  if ((roi & image) != roi) throw Error("exhaustiveTopK: roi outside the image");
  TopKMatches out(roi.width, roi.height, k, window);
  exhaustiveInto(Level(first, second, window), roi, QuerySet(), out);
  return out;
}

TopKMatches fastTopK(const FeatureMap& first, const FeatureMap& second, const SearchWindow& window,
                     const TopKSearchOptions& options, TopKTimings* timings) {
  checkPair(first, second, "fastTopK");
  checkWindowAndK(window, options.k, "fastTopK");
  if (options.coarse_k < options.k) throw Error("fastTopK: coarse_k must be >= k");
  if (options.coarsest_max_labels < 1 || options.refine_radius < 0 ||
      options.propagation_passes < 0 || options.random_samples < 0) {
    throw Error("fastTopK: invalid search options");
  }
  if (options.refine_parents < 0 || options.neighbour_parents < 0 || options.query_stride < 1) {
    throw Error("fastTopK: refine_parents / neighbour_parents must be >= 0, query_stride >= 1");
  }
  if (!options.query_mask.empty() &&
      (options.query_mask.type() != CV_8UC1 || options.query_mask.cols != first.width ||
       options.query_mask.rows != first.height)) {
    throw Error("fastTopK: query_mask must be CV_8UC1 of the image's size");
  }
  TopKTimings t;
  auto t0 = std::chrono::steady_clock::now();
  const auto lap = [&t0](double& into) {
    const auto now = std::chrono::steady_clock::now();
    into = std::chrono::duration<double>(now - t0).count();
    t0 = now;
  };
  // Pyramid: stop when the window is small enough for exhaustive search, or when a further
  // level would leave fewer labels than coarse_k or an image too small to match.
  std::vector<Level> levels;
  levels.emplace_back(first, second, window);
  {
    FeatureMap a, b;  // the float maps of the current coarsest level (after the first)
    const FeatureMap* fa = &first;
    const FeatureMap* fb = &second;
    while (levels.back().window.numLabels() > options.coarsest_max_labels) {
      const SearchWindow coarse_window = halve(levels.back().window);
      if (coarse_window.numLabels() < options.coarse_k || fa->width < 8 || fa->height < 8) break;
      FeatureMap ca = downsample(*fa);
      FeatureMap cb = downsample(*fb);
      a = std::move(ca);
      b = std::move(cb);
      fa = &a;
      fb = &b;
      levels.emplace_back(a, b, coarse_window);
    }
  }

  const int top = static_cast<int>(levels.size()) - 1;
  t.levels = top;
  const QuerySet query =
      makeQuerySet(first.width, first.height, options.query_stride, options.query_mask);
  lap(t.pyramid);
  if (top == 0) {  // the window is small enough: exhaustive on the queried pixels
    TopKMatches out(first.width, first.height, options.k, window);
    exhaustiveInto(levels[0], cv::Rect(0, 0, first.width, first.height), query, out);
    lap(t.finest);
    if (timings) *timings = t;
    return out;
  }
  const Level& coarsest = levels[top];
  TopKMatches current(coarsest.width(), coarsest.height(), options.coarse_k, coarsest.window);
  exhaustiveInto(coarsest, cv::Rect(0, 0, coarsest.width(), coarsest.height()), QuerySet(),
                 current);
  lap(t.coarsest);
  // The coarse levels at full density. Their lists are only partially ordered (best first,
  // worst last) except at level 1, whose sorted lists the finest level takes its best from.
  for (int l = top - 1; l >= 1; --l) {
    const int passes = options.propagation_passes;
    current = refineFromParent(levels[l], current, options.coarse_k, options.refine_radius,
                               l == 1 && passes == 0);
    TopKMatches next(current.width(), current.height(), current.k(), current.window());
    for (int p = 0; p < passes; ++p) {
      propagate(levels[l], current, options.random_samples,
                detail::mix64(options.seed + 1000003ull * l + p), l == 1 && p == passes - 1, next);
      std::swap(current, next);
    }
  }
  lap(t.coarse_levels);
  // (When level 1 is the exhaustive one, its bounded lists are sorted too.)
  TopKMatches out(first.width, first.height, options.k, window);
  refineFinest(levels[0], current, options, query, out);
  lap(t.finest);
  if (timings) *timings = t;
  return out;
}

TopKRecall measureRecall(const FeatureMap& first, const FeatureMap& second, const TopKMatches& fast,
                         cv::Rect crop) {
  checkPair(first, second, "measureRecall");
  if (fast.width() != first.width || fast.height() != first.height) {
    throw Error("measureRecall: the fast result does not cover the feature maps");
  }
  crop &= cv::Rect(0, 0, first.width, first.height);
  if (crop.empty()) throw Error("measureRecall: empty crop");
  const auto t0 = std::chrono::steady_clock::now();
  const TopKMatches ref = exhaustiveTopK(first, second, fast.window(), fast.k(), crop);
  TopKRecall r;
  r.exhaustive_seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const SearchWindow& win = fast.window();
  double overlap = 0, ratio = 0;
  int top1 = 0, within1 = 0, ratio_n = 0;
  for (int y = 0; y < crop.height; ++y) {
    for (int x = 0; x < crop.width; ++x) {
      const int n_ref = ref.count(x, y);
      if (n_ref == 0) continue;
      ++r.pixels;
      const int fx = crop.x + x, fy = crop.y + y;
      const int n_fast = fast.count(fx, fy);
      if (n_fast == 0) continue;
      const int32_t a = fast.labels(fx, fy)[0];
      const int32_t b = ref.labels(x, y)[0];
      top1 += a == b;
      within1 += std::abs(win.dx(a) - win.dx(b)) <= 1 && std::abs(win.dy(a) - win.dy(b)) <= 1;
      const int32_t* rl = ref.labels(x, y);
      int common = 0;
      for (int i = 0; i < n_fast; ++i) {
        common += std::find(rl, rl + n_ref, fast.labels(fx, fy)[i]) != rl + n_ref;
      }
      overlap += static_cast<double>(common) / n_ref;
      const float best = ref.scores(x, y)[0];
      if (best > 0) {
        ratio += fast.scores(fx, fy)[0] / best;
        ++ratio_n;
      }
    }
  }
  if (r.pixels > 0) {
    r.top1 = static_cast<double>(top1) / r.pixels;
    r.top1_within1 = static_cast<double>(within1) / r.pixels;
    r.topk_overlap = overlap / r.pixels;
  }
  r.top1_score_ratio = ratio_n ? ratio / ratio_n : 0;
  return r;
}

}  // namespace semantic_flow
