// Top-K matching search: the exhaustive reference against a naive brute force, the fast
// coarse-to-fine search against the exhaustive one, the census baseline, bad inputs.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/census_descriptor.h"
#include "semantic_flow/matcher/topk_matches.h"
// Internal: the candidate selection shared by the searches and the aggregation.
#include "../../src/matcher/match_kernels.h"

using semantic_flow::censusDescriptor;
using semantic_flow::Error;
using semantic_flow::exhaustiveTopK;
using semantic_flow::fastTopK;
using semantic_flow::FeatureMap;
using semantic_flow::measureRecall;
using semantic_flow::SearchWindow;
using semantic_flow::TopKMatches;
using semantic_flow::TopKSearchOptions;

namespace {

// Independent random vectors per pixel (no spatial structure).
FeatureMap randomFeatures(int w, int h, int dim, uint64_t seed) {
  FeatureMap f(w, h, dim);
  cv::RNG rng(seed);
  for (float& v : f.data) v = static_cast<float>(rng.gaussian(1.0));
  return f;
}

// Spatially smooth random unit vectors (each channel a blurred noise image, then every vector
// normalised so that the dot product is a cosine, largest for the identical vector): a texture
// that a coarse-to-fine search can follow, with a known best match.
FeatureMap smoothFeatures(int w, int h, int dim, uint64_t seed) {
  FeatureMap f(w, h, dim);
  cv::RNG rng(seed);
  cv::Mat m(h, w, CV_32F);
  for (int c = 0; c < dim; ++c) {
    rng.fill(m, cv::RNG::NORMAL, 0, 1);
    cv::GaussianBlur(m, m, cv::Size(0, 0), 1.5);
    for (int y = 0; y < h; ++y) {
      for (int x = 0; x < w; ++x) f.at(x, y)[c] = m.at<float>(y, x);
    }
  }
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      float* v = f.at(x, y);
      double n = 0;
      for (int c = 0; c < dim; ++c) n += double(v[c]) * v[c];
      for (int c = 0; c < dim; ++c) v[c] = static_cast<float>(v[c] / std::sqrt(n));
    }
  }
  return f;
}

// second(x, y) = first(x - sx, y - sy): true flow (sx, sy). Pixels of the second image with no
// source get an unrelated texture of the same kind (a clamped copy would create exact
// duplicates of the border vectors).
FeatureMap shifted(const FeatureMap& f, int sx, int sy, FeatureMap g) {
  for (int y = 0; y < f.height; ++y) {
    for (int x = 0; x < f.width; ++x) {
      const int xs = x - sx, ys = y - sy;
      if (xs < 0 || ys < 0 || xs >= f.width || ys >= f.height) continue;
      std::copy(f.at(xs, ys), f.at(xs, ys) + f.dim, g.at(x, y));
    }
  }
  return g;
}

}  // namespace

TEST(SearchWindow, LabelsRoundTripAndScaleWithWidth) {
  const SearchWindow w(3, 2);
  EXPECT_EQ(w.numLabels(), 7 * 5);
  for (int dy = -2; dy <= 2; ++dy) {
    for (int dx = -3; dx <= 3; ++dx) {
      const int32_t l = w.label(dx, dy);
      EXPECT_GE(l, 0);
      EXPECT_LT(l, w.numLabels());
      EXPECT_EQ(w.dx(l), dx);
      EXPECT_EQ(w.dy(l), dy);
    }
  }
  const SearchWindow kitti = SearchWindow::forImageWidth(1242);
  EXPECT_EQ(kitti.rx, 200);
  EXPECT_EQ(kitti.ry, 100);
  const SearchWindow half = SearchWindow::forImageWidth(621);
  EXPECT_EQ(half.rx, 100);
  EXPECT_EQ(half.ry, 50);
}

// Largest |f| of a map: the int8 quantisation step is max / 127.
double maxAbs(const FeatureMap& f) {
  double m = 0;
  for (float v : f.data) m = std::max(m, double(std::fabs(v)));
  return m;
}

// The banded, int8 exhaustive search against a naive double-precision brute force over the
// same window. Each element is off by at most half a step d_a, d_b, so a score is off by at most
// sum |a| d_b + |b| d_a + d_a d_b; labels are compared where the reference ranking is decided by
// more than twice that bound.
TEST(ExhaustiveTopK, MatchesNaiveBruteForce) {
  const int w = 23, h = 13, dim = 20, k = 6;  // dim not a multiple of 16 / 64
  const FeatureMap a = randomFeatures(w, h, dim, 1);
  const FeatureMap b = randomFeatures(w, h, dim, 2);
  const double da = maxAbs(a) / 127 / 2, db = maxAbs(b) / 127 / 2;
  const SearchWindow win(4, 3);
  const TopKMatches m = exhaustiveTopK(a, b, win, k);
  ASSERT_EQ(m.width(), w);
  ASSERT_EQ(m.height(), h);
  int compared = 0;
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      struct Ref {
        double score, bound;
        int32_t label;
      };
      std::vector<Ref> ref;
      for (int dy = -win.ry; dy <= win.ry; ++dy) {
        for (int dx = -win.rx; dx <= win.rx; ++dx) {
          if (x + dx < 0 || y + dy < 0 || x + dx >= w || y + dy >= h) continue;
          double s = 0, bound = 0;
          for (int c = 0; c < dim; ++c) {
            const double p = a.at(x, y)[c], q = b.at(x + dx, y + dy)[c];
            s += p * q;
            bound += std::fabs(p) * db + std::fabs(q) * da + da * db;
          }
          ref.push_back({s, bound, win.label(dx, dy)});
        }
      }
      std::sort(ref.begin(), ref.end(), [](auto& p, auto& q) { return p.score > q.score; });
      const int n = std::min<int>(k, ref.size());
      ASSERT_EQ(m.count(x, y), n);
      for (int i = 0; i < n; ++i) {
        EXPECT_NEAR(m.scores(x, y)[i], ref[i].score, ref[i].bound + 1e-4);
        const bool clear_above =
            i == 0 || ref[i - 1].score - ref[i].score > 2 * (ref[i - 1].bound + ref[i].bound);
        const bool clear_below =
            i + 1 >= static_cast<int>(ref.size()) ||
            ref[i].score - ref[i + 1].score > 2 * (ref[i].bound + ref[i + 1].bound);
        if (clear_above && clear_below) {
          EXPECT_EQ(m.labels(x, y)[i], ref[i].label);
          ++compared;
        }
      }
      for (int i = 1; i < n; ++i) EXPECT_GE(m.scores(x, y)[i - 1], m.scores(x, y)[i]);
    }
  }
  EXPECT_GT(compared, w * h / 4);  // the label comparison is not vacuous
}

TEST(ExhaustiveTopK, RoiIsTheSameAsTheFullImage) {
  const FeatureMap a = randomFeatures(20, 12, 16, 3);
  const FeatureMap b = randomFeatures(20, 12, 16, 4);
  const SearchWindow win(5, 3);
  const TopKMatches full = exhaustiveTopK(a, b, win, 8);
  const cv::Rect roi(7, 2, 6, 5);
  const TopKMatches part = exhaustiveTopK(a, b, win, 8, roi);
  ASSERT_EQ(part.width(), roi.width);
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      ASSERT_EQ(part.count(x, y), full.count(x + roi.x, y + roi.y));
      for (int i = 0; i < part.count(x, y); ++i) {
        EXPECT_EQ(part.labels(x, y)[i], full.labels(x + roi.x, y + roi.y)[i]);
        EXPECT_EQ(part.scores(x, y)[i], full.scores(x + roi.x, y + roi.y)[i]);
      }
    }
  }
}

// A window small enough for the coarsest level makes fastTopK exhaustive: identical results.
TEST(FastTopK, SmallWindowIsExhaustive) {
  const FeatureMap a = randomFeatures(30, 20, 32, 5);
  const FeatureMap b = shifted(a, 2, -1, randomFeatures(30, 20, 32, 55));
  const SearchWindow win(6, 4);
  TopKSearchOptions o;
  o.k = 10;
  o.coarse_k = 10;
  const TopKMatches fast = fastTopK(a, b, win, o);
  const TopKMatches ref = exhaustiveTopK(a, b, win, 10);
  for (int y = 0; y < 20; ++y) {
    for (int x = 0; x < 30; ++x) {
      ASSERT_EQ(fast.count(x, y), ref.count(x, y));
      for (int i = 0; i < ref.count(x, y); ++i) {
        EXPECT_EQ(fast.labels(x, y)[i], ref.labels(x, y)[i]);
      }
    }
  }
  const auto r = measureRecall(a, b, fast, cv::Rect(0, 0, 30, 20));
  EXPECT_EQ(r.pixels, 600);
  EXPECT_DOUBLE_EQ(r.top1, 1.0);
  EXPECT_DOUBLE_EQ(r.topk_overlap, 1.0);
}

// The coarse-to-fine path (two pyramid levels here) on a smooth texture with a planted shift:
// the best label is the shift wherever it lies inside the image, and the top-K equals the
// exhaustive top-K on (nearly) every pixel.
TEST(FastTopK, CoarseToFineFindsThePlantedShiftAndTheExhaustiveTopK) {
  const int w = 96, h = 64, sx = 9, sy = -4;
  const FeatureMap a = smoothFeatures(w, h, 32, 6);
  const FeatureMap b = shifted(a, sx, sy, smoothFeatures(w, h, 32, 56));
  const SearchWindow win(16, 8);  // 33x17 = 561 labels
  TopKSearchOptions o;
  o.k = 12;
  o.coarse_k = 12;
  o.coarsest_max_labels = 60;  // 561 -> 153 -> 45: two coarser levels
  const TopKMatches fast = fastTopK(a, b, win, o);
  const TopKMatches ref = exhaustiveTopK(a, b, win, o.k);
  int inside = 0, planted = 0, equal_sets = 0;
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      // Pixels whose true match lies in the second image.
      if (x + sx >= 0 && x + sx < w && y + sy >= 0 && y + sy < h) {
        ++inside;
        const int32_t best = fast.labels(x, y)[0];
        planted += win.dx(best) == sx && win.dy(best) == sy;
      }
      std::vector<int32_t> f(fast.labels(x, y), fast.labels(x, y) + fast.count(x, y));
      std::vector<int32_t> e(ref.labels(x, y), ref.labels(x, y) + ref.count(x, y));
      std::sort(f.begin(), f.end());
      std::sort(e.begin(), e.end());
      equal_sets += f == e;
    }
  }
  EXPECT_EQ(planted, inside);
  EXPECT_GE(equal_sets, 0.97 * w * h);
  const auto r = measureRecall(a, b, fast, cv::Rect(20, 10, 40, 30));
  EXPECT_GE(r.top1, 0.99);
  EXPECT_GE(r.topk_overlap, 0.97);
  EXPECT_LE(r.top1_score_ratio, 1.0 + 1e-6);
}

// Deterministic, and the same lists when the caller asks for the steps' timings, which count
// the pyramid's levels (25x13 = 325 labels -> 13x7 = 91 -> 7x5 = 35: two levels above the
// finest).
TEST(FastTopK, IsDeterministic) {
  const FeatureMap a = smoothFeatures(64, 40, 16, 7);
  const FeatureMap b = shifted(a, -5, 2, smoothFeatures(64, 40, 16, 57));
  TopKSearchOptions o;
  o.k = 8;
  o.coarse_k = 8;
  o.coarsest_max_labels = 50;
  const TopKMatches m1 = fastTopK(a, b, SearchWindow(12, 6), o);
  semantic_flow::TopKTimings t;
  t.finest = -1;
  const TopKMatches m2 = fastTopK(a, b, SearchWindow(12, 6), o, &t);
  EXPECT_EQ(t.levels, 2);
  EXPECT_GE(t.pyramid, 0.0);
  EXPECT_GE(t.coarsest, 0.0);
  EXPECT_GE(t.coarse_levels, 0.0);
  EXPECT_GE(t.finest, 0.0);
  for (int y = 0; y < 40; ++y) {
    for (int x = 0; x < 64; ++x) {
      ASSERT_EQ(m1.count(x, y), m2.count(x, y));
      for (int i = 0; i < m1.count(x, y); ++i) ASSERT_EQ(m1.labels(x, y)[i], m2.labels(x, y)[i]);
    }
  }
}

// A masked / strided query gives exactly the full search's lists on the queried pixels (the
// finest level is a per-pixel function of the coarse ones) and nothing elsewhere; both through
// the coarse-to-fine path and the exhaustive one (small window).
TEST(FastTopK, MaskedAndStridedQueriesEqualTheFullSearch) {
  const int w = 96, h = 64;
  const FeatureMap a = smoothFeatures(w, h, 32, 8);
  const FeatureMap b = shifted(a, 7, 3, smoothFeatures(w, h, 32, 58));
  cv::Mat mask = cv::Mat::zeros(h, w, CV_8U);
  cv::circle(mask, cv::Point(40, 30), 12, cv::Scalar(255), -1);
  for (const SearchWindow& win : {SearchWindow(16, 8), SearchWindow(5, 3)}) {
    TopKSearchOptions o;
    o.k = 8;
    o.coarse_k = 10;
    o.coarsest_max_labels = 60;
    const TopKMatches full = fastTopK(a, b, win, o);
    // (stride, mask): grid + mask, the mask alone (a grid of one pixel), a grid alone.
    for (const auto& [stride, use_mask] : {std::pair{3, true}, {1000, true}, {4, false}}) {
      TopKSearchOptions q = o;
      q.query_stride = stride;
      if (use_mask) q.query_mask = mask;
      const TopKMatches part = fastTopK(a, b, win, q);
      int queried = 0;
      for (int y = 0; y < h; ++y) {
        for (int x = 0; x < w; ++x) {
          const bool expect =
              (x % stride == 0 && y % stride == 0) || (use_mask && mask.at<uint8_t>(y, x));
          if (!expect) {
            ASSERT_EQ(part.count(x, y), 0) << x << "," << y;
            continue;
          }
          ++queried;
          ASSERT_EQ(part.count(x, y), full.count(x, y)) << x << "," << y;
          for (int i = 0; i < full.count(x, y); ++i) {
            ASSERT_EQ(part.labels(x, y)[i], full.labels(x, y)[i]);
            ASSERT_EQ(part.scores(x, y)[i], full.scores(x, y)[i]);
          }
        }
      }
      EXPECT_GT(queried, 150);
    }
  }
  TopKSearchOptions bad;
  bad.k = 8;
  bad.query_mask = cv::Mat::zeros(h + 1, w, CV_8U);
  EXPECT_THROW(fastTopK(a, b, SearchWindow(16, 8), bad), Error);
  bad.query_mask = cv::Mat();
  bad.query_stride = 0;
  EXPECT_THROW(fastTopK(a, b, SearchWindow(16, 8), bad), Error);
}

TEST(TopKMatches, BestFlowAndScore) {
  const SearchWindow win(2, 1);
  TopKMatches m(2, 1, 3, win);
  m.labels(0, 0)[0] = win.label(-1, 1);
  m.scores(0, 0)[0] = 0.5f;
  m.setCount(0, 0, 1);
  const cv::Mat flow = m.bestFlow();
  const cv::Mat score = m.bestScore();
  EXPECT_EQ(flow.at<cv::Vec2f>(0, 0), cv::Vec2f(-1.f, 1.f));
  EXPECT_TRUE(std::isnan(flow.at<cv::Vec2f>(0, 1)[0]));
  EXPECT_FLOAT_EQ(score.at<float>(0, 0), 0.5f);
  EXPECT_TRUE(std::isnan(score.at<float>(0, 1)));
  EXPECT_THROW(m.setCount(1, 0, 4), Error);
}

TEST(TopK, BadInputsThrow) {
  const FeatureMap a = randomFeatures(10, 8, 8, 8);
  const FeatureMap b = randomFeatures(10, 8, 8, 9);
  const FeatureMap wrong_size = randomFeatures(11, 8, 8, 9);
  const FeatureMap wrong_dim = randomFeatures(10, 8, 4, 9);
  const SearchWindow win(1, 1);  // 9 labels
  EXPECT_THROW(exhaustiveTopK(a, wrong_size, win, 3), Error);
  EXPECT_THROW(exhaustiveTopK(a, wrong_dim, win, 3), Error);
  EXPECT_THROW(exhaustiveTopK(a, b, win, 10), Error);  // K > window size
  EXPECT_THROW(exhaustiveTopK(a, b, win, 0), Error);
  EXPECT_THROW(exhaustiveTopK(a, b, win, 3, cv::Rect(5, 5, 10, 10)), Error);
  EXPECT_THROW(exhaustiveTopK(FeatureMap(), FeatureMap(), win, 3), Error);
  TopKSearchOptions o;
  o.k = 10;
  EXPECT_THROW(fastTopK(a, b, win, o), Error);  // K > window size
  o.k = 3;
  o.coarse_k = 2;
  EXPECT_THROW(fastTopK(a, b, win, o), Error);  // coarse_k < k
  o.coarse_k = 3;
  EXPECT_THROW(fastTopK(a, wrong_size, win, o), Error);
  FeatureMap nan_map = b;
  nan_map.data[17] = std::nanf("");
  EXPECT_THROW(fastTopK(a, nan_map, win, o), Error);
  const TopKMatches m = fastTopK(a, b, win, o);
  EXPECT_THROW(measureRecall(a, b, m, cv::Rect(20, 20, 5, 5)), Error);  // crop outside
  EXPECT_THROW(measureRecall(wrong_size, wrong_size, m, cv::Rect(0, 0, 4, 4)), Error);
}

// ---------------------------------------------------------------- census baseline

TEST(Census, DescriptorEncodesDarkerNeighbours) {
  cv::Mat img(9, 11, CV_8U, cv::Scalar(50));
  img.at<uint8_t>(4, 5) = 200;  // a bright dot: every neighbour of it is darker
  const FeatureMap f = censusDescriptor(img);
  ASSERT_EQ(f.dim, 64);  // 9x7 - 1 = 62 comparisons, padded to 64
  const float on = 1.f / std::sqrt(62.f);
  const float* centre = f.at(5, 4);
  for (int c = 0; c < 62; ++c) EXPECT_FLOAT_EQ(centre[c], on);
  EXPECT_FLOAT_EQ(centre[62], 0.f);
  EXPECT_FLOAT_EQ(centre[63], 0.f);
  // A flat area: no neighbour is darker.
  for (int c = 0; c < 62; ++c) EXPECT_FLOAT_EQ(f.at(0, 0)[c], -on);
  // Self-similarity is the full score 1.
  double self = 0;
  for (int c = 0; c < 64; ++c) self += double(centre[c]) * centre[c];
  EXPECT_NEAR(self, 1.0, 1e-5);
}

TEST(Census, RecoversAShiftThroughTheTopKSearch) {
  cv::Mat noise(60, 90, CV_8U);
  cv::RNG rng(11);
  rng.fill(noise, cv::RNG::UNIFORM, 0, 256);
  cv::GaussianBlur(noise, noise, cv::Size(0, 0), 1.0);
  const int sx = 6, sy = 3;
  cv::Mat moved;
  const cv::Mat t = (cv::Mat_<double>(2, 3) << 1, 0, sx, 0, 1, sy);
  cv::warpAffine(noise, moved, t, noise.size(), cv::INTER_NEAREST, cv::BORDER_REPLICATE);
  const FeatureMap a = censusDescriptor(noise);
  const FeatureMap b = censusDescriptor(moved);
  const SearchWindow win(12, 6);
  TopKSearchOptions o;
  o.k = 10;
  o.coarse_k = 10;
  o.coarsest_max_labels = 100;
  const TopKMatches m = fastTopK(a, b, win, o);
  const TopKMatches ref = exhaustiveTopK(a, b, win, o.k);
  int inside = 0, right = 0, right_ref = 0;
  for (int y = 5; y + sy < 60 - 5; ++y) {
    for (int x = 5; x + sx < 90 - 5; ++x) {
      ++inside;
      right += win.dx(m.labels(x, y)[0]) == sx && win.dy(m.labels(x, y)[0]) == sy;
      right_ref += win.dx(ref.labels(x, y)[0]) == sx && win.dy(ref.labels(x, y)[0]) == sy;
    }
  }
  EXPECT_GE(right, 0.95 * inside) << right_ref;
  EXPECT_GE(right, right_ref - inside / 100);
}

TEST(Census, BadInputsThrow) {
  EXPECT_THROW(censusDescriptor(cv::Mat()), Error);
  EXPECT_THROW(censusDescriptor(cv::Mat(5, 5, CV_32F, cv::Scalar(0))), Error);
  semantic_flow::CensusOptions even;
  even.window_width = 8;
  EXPECT_THROW(censusDescriptor(cv::Mat(5, 5, CV_8U, cv::Scalar(0)), even), Error);
  cv::Mat bgr(6, 7, CV_8UC3, cv::Scalar(10, 20, 30));
  EXPECT_EQ(censusDescriptor(bgr).width, 7);
}

// The candidate selection every search step and the aggregation run (match_kernels.h): the
// vectorised rank selection against std::nth_element, and selectBest against a full sort by
// the candidates' order (score, then label), on short arrays with and without ties.
TEST(TopK, CandidateSelectionEqualsAFullSort) {
  namespace d = semantic_flow::detail;
  std::mt19937 rng(7);
  for (int trial = 0; trial < 3000; ++trial) {
    const int m = 1 + static_cast<int>(rng() % 700);
    const bool ties = trial % 2 == 0;  // few distinct values: many ties at every rank
    std::vector<d::Candidate> c(m);
    for (int i = 0; i < m; ++i) {
      const float v = ties ? static_cast<float>(rng() % 7) - 3.f
                           : std::uniform_real_distribution<float>(-5.f, 5.f)(rng);
      c[i] = {v, static_cast<int32_t>(rng() % 100000)};
    }
    const int k = static_cast<int>(rng() % m);
    std::vector<float> values(m), reference(m);
    for (int i = 0; i < m; ++i) values[i] = reference[i] = c[i].score;
    std::nth_element(reference.begin(), reference.begin() + k, reference.end(),
                     std::greater<float>());
    ASSERT_EQ(d::valueOfRank(values.data(), m, k), reference[k]) << "m " << m << " k " << k;

    const int n = 1 + static_cast<int>(rng() % std::min(m, 40));
    std::vector<d::Candidate> sorted = c;
    std::sort(sorted.begin(), sorted.end());
    for (bool full : {true, false}) {
      std::vector<d::Candidate> got = c;
      d::selectBest(got.data(), m, n, full);
      ASSERT_EQ(got[0].label, sorted[0].label);
      ASSERT_EQ(got[n - 1].label, sorted[n - 1].label) << "m " << m << " n " << n;
      std::vector<d::Candidate> best(got.begin(), got.begin() + n);
      std::sort(best.begin(), best.end());
      for (int i = 0; i < n; ++i) ASSERT_EQ(best[i].label, sorted[i].label);
      if (full) {
        for (int i = 0; i < n; ++i) ASSERT_EQ(got[i].label, sorted[i].label);
      }
    }
  }
}
